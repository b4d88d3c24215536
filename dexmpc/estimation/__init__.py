"""From what the plant reports to the state the planner plans from: observation -> estimate.

`FullStateEstimator` (``--feedback full``): the plant's state, copied (a plant of the planner's
own model) or mapped by name from its true sensors (a twin). `ShadowEstimator` (``--feedback
markers``, the paper's setting): the planner's own simulation runs alongside the plant with the same
commands, and only the ball's position, from motion-capture markers through `BallTracker`, is
injected into it at the control rate."""

from __future__ import annotations

from typing import Literal

import numpy as np

from dexmpc.estimation.base import Estimate, Estimator
from dexmpc.estimation.full_state import FullStateEstimator
from dexmpc.estimation.shadow import ShadowEstimator
from dexmpc.models.scene import Scene
from dexmpc.sensing.tracker import TrackerConfig

FEEDBACK_MODES = ("full", "markers")
# --joint-feedback's values -> the estimator's joint_feedback
JOINT_FEEDBACK: dict[str, bool | Literal["ekf"]] = {"none": False, "true": True, "ekf": "ekf"}


def build_estimator(
    feedback: str,
    scene: Scene,
    initial_ctrl: np.ndarray,
    *,
    joint_feedback: bool | Literal["ekf"] = False,
    tracker: TrackerConfig | None = None,
    seed: int = 0,
    ball_offset: np.ndarray | None = None,
) -> Estimator:
    """The estimator of a ``--feedback`` mode for a planner on `scene`; `ball_offset` (palm frame,
    m, markers only): added to every tracked ball position (dexmpc/estimation/offset.py)."""
    if feedback == "full":
        if ball_offset is not None:
            raise ValueError("a ball offset is only used with markers feedback")
        return FullStateEstimator(scene)
    if feedback == "markers":
        return ShadowEstimator(
            scene, initial_ctrl, tracker, joint_feedback=joint_feedback, seed=seed, ball_offset=ball_offset
        )
    raise ValueError(f"unknown feedback {feedback!r}; choose from {', '.join(FEEDBACK_MODES)}")


__all__ = [
    "FEEDBACK_MODES",
    "JOINT_FEEDBACK",
    "Estimate",
    "Estimator",
    "FullStateEstimator",
    "ShadowEstimator",
    "build_estimator",
]
