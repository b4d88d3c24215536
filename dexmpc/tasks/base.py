"""What every task provides to the closed loop."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import mujoco
import numpy as np

from dexmpc.cost.objective import Objective
from dexmpc.cost.residuals import Targets
from dexmpc.cost.weights import CostConfig
from dexmpc.models.p0_params import ACTUATOR_NAMES
from dexmpc.models.scene import FLOOR_DEPTH, Scene
from dexmpc.planners.predictive_sampling import PlannerConfig

# A relaxed cupped hand that cradles the ball on a palm tilted fingertips-down (rad, per actuator).
HOLD_POSE = np.array([1.2, 0.0, 0.3, 0.4, 0.6, 0.4, 0.6, 0.4, 0.6, 0.4, 0.6])
FLAT_POSE = np.zeros(len(ACTUATOR_NAMES))


class TaskError(ValueError):
    """Bad task name or option; the message is one line for the user."""


@dataclass
class EpisodeLog:
    """The plant at every control step, plus the chosen plan's per-term costs."""

    times: list[float] = field(default_factory=list)
    sensordata: list[np.ndarray] = field(default_factory=list)
    term_costs: list[dict[str, float]] = field(default_factory=list)
    drop_times: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)  # rendered frames, when asked for

    def array(self) -> np.ndarray:
        return np.asarray(self.sensordata)


class Task(ABC):
    name: str = ""
    planner_defaults: PlannerConfig = PlannerConfig()
    default_cost: CostConfig = CostConfig()
    scene_overrides: ClassVar[dict] = {}  # SceneOptions fields this task needs (e.g. an arm)
    handles_drops: bool = True  # the loop re-places a dropped ball; a task may manage it itself
    drop_distance: float | None = 0.12  # m; None for tasks whose ball flies (it may be far, not lost)
    # the task's fixed targets, copied into each instance's Targets (an episode may retarget its own)
    flat_pose: ClassVar[np.ndarray] = FLAT_POSE  # Flat Hand's pose
    in_hand_point: ClassVar[np.ndarray] = np.zeros(3)  # In Hand's point, from the palm's optimal point

    def __init__(
        self, scene: Scene, cost: CostConfig | None = None, in_hand_point: Sequence[float] | None = None
    ) -> None:
        self.scene = scene
        self.cost = cost or self.default_cost
        point = self.in_hand_point if in_hand_point is None else _point(in_hand_point, "in_hand_point")
        self.targets = Targets(hold_pose=HOLD_POSE.copy(), flat_pose=self.flat_pose.copy(), in_hand_point=point.copy())
        self.objective = Objective(scene, self.cost, self.targets)

    @classmethod
    def defaults_for(cls, **options: object) -> tuple[CostConfig, PlannerConfig]:
        """The default cost and planner settings for these task options (a task may tune them per
        option, e.g. rolling per axis). A weights file is merged over this cost."""
        return cls.default_cost, cls.planner_defaults

    def initial_ctrl(self) -> np.ndarray:
        """Hand in the hold pose; an arm (if any) at its home pose."""
        ctrl = np.concatenate([HOLD_POSE, self.scene.arm_home])
        return np.clip(ctrl, self.scene.ctrl_low, self.scene.ctrl_high)

    def update_targets(self, sensordata: np.ndarray, time: float) -> None:  # noqa: B027 (optional hook)
        """Called once per control step with the plant's sensors, before planning."""

    def on_reset(self, data: mujoco.MjData, rng: np.random.Generator) -> None:  # noqa: B027 (optional hook)
        """Called once after the plant is reset, before the first control step."""

    def after_control_step(self, data: mujoco.MjData, rng: np.random.Generator) -> str:
        """Called after each control period of plant motion. Return "continue", "reset" (the task
        re-posed the plant: restart the planner from the hand's initial commands) or "stop"."""
        return "continue"

    def floor_height(self, ball_radius: float) -> float:
        """World z below which the ball counts as on the floor."""
        return float(getattr(self.scene, "floor_z", -FLOOR_DEPTH)) + ball_radius + 0.005

    def is_dropped(self, sensordata: np.ndarray) -> bool:
        """The ball has left the hand: more than a radius below the palm plane at its resting
        point (it fell past an edge), on the floor, or (when the task sets `drop_distance`)
        farther than that from the palm's optimal point."""
        r = self.scene.options.ball_radius
        rel = self.scene.sensor(sensordata, "ball_pos")
        world_z = self.scene.sensor(sensordata, "ball_world_pos")[2]
        far = self.drop_distance is not None and np.linalg.norm(rel) > self.drop_distance
        return bool(rel[2] < -r or far or world_z < self.floor_height(r))

    @abstractmethod
    def metrics(self, log: EpisodeLog, duration: float) -> dict[str, float]:
        """The task's metrics from a finished episode."""

    def describe(self) -> dict:
        """Task options for the JSON config block (a task adds its own to these)."""
        return {"in_hand_point_m": self.targets.in_hand_point.tolist()}


def _point(value: Sequence[float], what: str) -> np.ndarray:
    """Three finite metres (a hand-frame offset); TaskError in one line otherwise."""
    try:
        point = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise TaskError(f"{what} must be three numbers in metres (got {value!r})") from None
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        raise TaskError(f"{what} must be three finite numbers in metres (got {value!r})")
    return point
