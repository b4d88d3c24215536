"""Ball flipping: toss the ball about 15 cm above the palm and catch it, over and over.

Two variants: the hand alone on its 20-degree mount, and the hand on a Panda arm (joints 4 and 6
actuated) with a target band of 8-12 cm.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import ClassVar

import numpy as np

from dexmpc.cost.weights import TERM_NAMES, CostConfig
from dexmpc.models.scene import Scene
from dexmpc.tasks.base import DEFAULTS_DIR, AdaptGoal, EpisodeLog, Task, format_number, metric_value
from dexmpc.tasks.flip_metrics import flip_metrics

SCORE_TARGET_HEIGHT = 0.15  # m: the paper's flip height, the score's target
FLIP_RATE_GAIN = 0.01  # score per flip per minute
FLIP_DROP_PENALTY = 0.05  # score per drop per minute
ARM_BAND = (0.08, 0.12)  # m: the paper's flip-height band on the arm, the arm score's target


class FlippingTask(Task):
    name = "flipping"
    defaults_file = DEFAULTS_DIR / "flipping.toml"
    drop_distance = None  # in flight the ball is far from the palm without being lost
    metric_names = (
        "flip_height_m", "flip_height_max_m", "flips_per_minute", "flips", "drops_per_minute", "drops", "duration_s"
    )
    # the paper's exhaustive-search result (9.6 cm, 48 flips/min, 1 drop/min) scores 1.07; its VLM
    # result (14.0 cm, 91 flips/min, 33 drops/min) 0.19, matching the paper's preference
    score_formula = (
        f"1 - |flip_height_m - {SCORE_TARGET_HEIGHT:g}| / {SCORE_TARGET_HEIGHT:g}"
        f" + {FLIP_RATE_GAIN:g} * flips_per_minute - {FLIP_DROP_PENALTY:g} * drops_per_minute"
    )
    score_metrics = ("flip_height_m", "flips_per_minute", "drops_per_minute")
    description = "Flip the ball while ensuring it does not fall down"
    tunable_terms = tuple(t for t in TERM_NAMES if t != "panda_actuator")  # with Landing
    prompt_notes = "flipping.md"
    adapt_goal = AdaptGoal(rule="flip", target=SCORE_TARGET_HEIGHT)

    def __init__(
        self,
        scene: Scene,
        cost: CostConfig | None = None,
        target_height: float | None = None,
        in_hand_point: Sequence[float] | None = None,
        hold_pose: Mapping[str, float] | None = None,
    ) -> None:
        super().__init__(scene, cost, in_hand_point, hold_pose)
        default = self.target_default("target_height")
        self.target_height = float(default if target_height is None else target_height)
        self.targets.height = self.target_height

    @classmethod
    def _flip_terms(cls, metrics: Mapping[str, object]) -> tuple[float, float, float]:
        height = metric_value(metrics, "flip_height_m", missing_zero=True)  # no flips: no height
        return height, metric_value(metrics, "flips_per_minute"), metric_value(metrics, "drops_per_minute")

    @classmethod
    def score(cls, metrics: Mapping[str, object]) -> float:
        height, flips, drops = cls._flip_terms(metrics)
        height_term = 1.0 - abs(height - SCORE_TARGET_HEIGHT) / SCORE_TARGET_HEIGHT
        return height_term + FLIP_RATE_GAIN * flips - FLIP_DROP_PENALTY * drops

    @classmethod
    def metrics_text(cls, metrics: Mapping[str, float]) -> str:
        return (
            f"{format_number(100 * metrics.get('flip_height_m', 0.0), 1)} cm, "
            f"{format_number(metrics.get('flips_per_minute'), 1)} flips/min, "
            f"{format_number(metrics.get('drops_per_minute'), 1)} drops/min"
        )

    @classmethod
    def plot_series(cls, sensor: object, data: np.ndarray, task_options: Mapping[str, object]) -> dict:
        heights = sensor(data, "ball_pos")[:, 2].copy()  # type: ignore[operator]
        return {"ball_height": heights, "target_height": task_options.get("target_height_m")}

    def metrics(self, log: EpisodeLog, duration: float) -> dict[str, float]:
        data = log.array()
        heights = self.scene.sensor(data, "ball_pos")[:, 2] if len(data) else np.zeros(0)
        return flip_metrics(np.asarray(log.times), heights, log.drop_times, duration)

    def describe(self) -> dict:
        return {**super().describe(), "target_height_m": self.target_height}


class FlippingArmTask(FlippingTask):
    """Flipping with the hand on a Panda arm; the tray, wristward In Hand point and 18-cm Height
    target of the hand alone, with a far stiffer In Hand x (the paper's band is 8-12 cm)."""

    name = "flipping_arm"
    defaults_file = DEFAULTS_DIR / "flipping_arm.toml"  # merged over flipping.toml
    tunable_terms = TERM_NAMES  # with the arm's
    score_formula = (
        f"1 - dist(flip_height_m, [{ARM_BAND[0]:g}, {ARM_BAND[1]:g}]) / {sum(ARM_BAND) / 2:.2f}"
        f" + {FLIP_RATE_GAIN:g} * flips_per_minute - {FLIP_DROP_PENALTY:g} * drops_per_minute"
    )
    prompt_notes = "flipping_arm.md"
    adapt_goal = AdaptGoal(rule="flip", target=sum(ARM_BAND) / 2)
    scene_overrides: ClassVar[dict] = {"arm": True}

    @classmethod
    def score(cls, metrics: Mapping[str, object]) -> float:
        height, flips, drops = cls._flip_terms(metrics)
        low, high = ARM_BAND
        centre = 0.5 * (low + high)
        distance = max(low - height, 0.0, height - high)  # 0 inside the band
        return 1.0 - distance / centre + FLIP_RATE_GAIN * flips - FLIP_DROP_PENALTY * drops
