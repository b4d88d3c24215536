"""Ball rolling about a hand-frame axis at a desired 1 rad/s.

Each control step the target orientation becomes the ball's current orientation turned 60 degrees
about the axis (as the paper does on hardware), so the planner always chases a rotation ahead.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import ClassVar

import numpy as np

from dexmpc.cost.residuals import axis_angle_quat, quat_multiply
from dexmpc.cost.weights import CostConfig
from dexmpc.models.scene import Scene
from dexmpc.planners.sampling import SamplingConfig
from dexmpc.tasks.base import (
    DEFAULTS_DIR,
    AdaptGoal,
    EpisodeLog,
    EvalEpisode,
    Task,
    TaskError,
    format_number,
    metric_value,
)

AXES: dict[str, np.ndarray] = {
    f"{sign}{name}": s * np.eye(3)[i] for i, name in enumerate("xyz") for sign, s in (("+", 1.0), ("-", -1.0))
}

LEAD_ANGLE = np.deg2rad(60.0)
DESIRED_SPEED = 1.0  # rad/s
DROP_PENALTY = 0.1  # score per drop per minute


def parse_axis(text: str) -> str:
    key = text.strip().lower()
    if key in ("x", "y", "z"):
        key = "+" + key
    if key not in AXES:
        raise TaskError(f"unknown axis {text!r}; choose from {', '.join(AXES)}")
    return key


class RollingTask(Task):
    name = "rolling"
    defaults_file = DEFAULTS_DIR / "rolling.toml"  # per-axis weights and planner in its [axis."..."] tables
    option_choices: ClassVar[dict[str, tuple]] = {"axis": tuple(AXES)}  # the options with their own defaults
    metric_names = ("rotational_velocity_rad_s", "drops_per_minute", "drops", "duration_s")
    # 1.0 = the target speed and no drops; one drop per minute costs as much as 0.1 rad/s of speed error
    score_formula = f"1 - |rotational_velocity_rad_s - {DESIRED_SPEED:g}| - {DROP_PENALTY:g} * drops_per_minute"
    score_metrics = ("rotational_velocity_rad_s", "drops_per_minute")
    description = "Rotate the ball while ensuring it does not fall down"
    prompt_notes = "rolling.md"
    adapt_goal = AdaptGoal(rule="rotate", target=DESIRED_SPEED)

    def __init__(
        self,
        scene: Scene,
        cost: CostConfig | None = None,
        axis: str = "-y",
        in_hand_point: Sequence[float] | None = None,
        hold_pose: Mapping[str, float] | None = None,
    ) -> None:
        default_cost, self.planner_defaults = self.defaults_for(axis=axis)
        super().__init__(scene, cost or default_cost, in_hand_point, hold_pose)
        self.axis_name = parse_axis(axis)
        self.axis = AXES[self.axis_name]
        self._lead = axis_angle_quat(self.axis, LEAD_ANGLE)

    @classmethod
    def defaults_for(cls, axis: str = "-y", **options: object) -> tuple[CostConfig, SamplingConfig]:
        return cls.option_defaults("axis", parse_axis(axis))

    @classmethod
    def eval_episodes(cls, eval_options: Mapping[str, object]) -> list[EvalEpisode]:
        """One episode per axis: rolling_+x ... rolling_-z."""
        return [EvalEpisode(f"{cls.name}_{axis}", {"axis": axis}) for axis in AXES]

    @classmethod
    def score(cls, metrics: Mapping[str, object]) -> float:
        omega = metric_value(metrics, "rotational_velocity_rad_s")  # negative when it rolls the wrong way
        drops = metric_value(metrics, "drops_per_minute")
        return 1.0 - abs(omega - DESIRED_SPEED) / DESIRED_SPEED - DROP_PENALTY * drops

    @classmethod
    def metrics_text(cls, metrics: Mapping[str, float]) -> str:
        speed, drops = metrics.get("rotational_velocity_rad_s"), metrics.get("drops_per_minute")
        return f"{format_number(speed, 2)} rad/s, {format_number(drops, 1)} drops/min"

    @classmethod
    def plot_series(cls, sensor: object, data: np.ndarray, task_options: Mapping[str, object]) -> dict:
        axis = str(task_options.get("axis", "-y"))
        omega = sensor(data, "ball_angvel") @ AXES[axis]  # type: ignore[operator]
        return {"axis": axis, "angular_velocity": omega, "desired_speed": DESIRED_SPEED}

    def update_targets(self, sensordata: np.ndarray, time: float) -> None:
        quat = self.scene.sensor(sensordata, "ball_quat")
        # turn about the hand-frame axis: left-multiply the hand-frame orientation
        self.targets.ball_quat = quat_multiply(self._lead, quat)

    def metrics(self, log: EpisodeLog, duration: float) -> dict[str, float]:
        data = log.array()
        omega = self.scene.sensor(data, "ball_angvel") @ self.axis if len(data) else np.zeros(1)
        minutes = max(duration, 1e-9) / 60.0
        return {
            "rotational_velocity_rad_s": float(np.mean(omega)),
            "drops_per_minute": len(log.drop_times) / minutes,
            "drops": float(len(log.drop_times)),
            "duration_s": float(duration),
        }

    def describe(self) -> dict:
        return {
            **super().describe(),
            "axis": self.axis_name,
            "desired_speed_rad_s": DESIRED_SPEED,
            "lead_angle_deg": 60.0,
        }
