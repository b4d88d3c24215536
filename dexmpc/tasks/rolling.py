"""Ball rolling about a hand-frame axis at a desired 1 rad/s.

Each control step the target orientation becomes the ball's current orientation turned 60 degrees
about the axis (as the paper does on hardware), so the planner always chases a rotation ahead.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dexmpc.cost.residuals import axis_angle_quat, quat_multiply
from dexmpc.cost.weights import CostConfig, NormChoice, Weights
from dexmpc.models.scene import Scene
from dexmpc.planners.predictive_sampling import PlannerConfig
from dexmpc.tasks.base import EpisodeLog, Task, TaskError

AXES: dict[str, np.ndarray] = {
    f"{sign}{name}": s * np.eye(3)[i] for i, name in enumerate("xyz") for sign, s in (("+", 1.0), ("-", -1.0))
}

LEAD_ANGLE = np.deg2rad(60.0)
DESIRED_SPEED = 1.0  # rad/s

# The paper's exhaustive-search rolling weights (Section IV-A).
PAPER_WEIGHTS = Weights(
    in_hand=(1000, 1000, 1000),
    orientation=20,
    linear_velocity=(10, 10, 10),
    height=0,
    flat_hand=0,
    hold_ball=10,
    faive_actuator=0.1,
)


# Our defaults: the paper's weights with In Hand raised to (2e4, 2e4, 1e3). With the paper's
# In Hand 1000 the 60-degree orientation target outweighs a 3 cm offset and the ball is rolled off
# the palm (60 s, seed 0: 13-52 drops/min on five of six axes); the stronger pull keeps it in
# (30 s, seed 0: 0-2 drops/min on +x, +y, -y, +z) at the price of speed.
TUNED_WEIGHTS = PAPER_WEIGHTS.model_copy(update={"in_hand": (20000.0, 20000.0, 1000.0)})


def _tuned(in_hand: tuple[float, float, float], orientation: float, lin_vel: float, hold: float) -> Weights:
    """TUNED_WEIGHTS with the four terms the per-axis searches varied."""
    return TUNED_WEIGHTS.model_copy(
        update={"in_hand": in_hand, "orientation": orientation, "linear_velocity": (lin_vel,) * 3, "hold_ball": hold}
    )


@dataclass(frozen=True)
class AxisTuning:
    """An axis's default weights and the planner settings that differ from Table I."""

    weights: Weights
    sigma: float
    iterations: int  # lock-step planner iterations per control step (PlannerConfig.iterations)


# Per-axis defaults. Weights and sigma: log-uniform random search (40-60 s episodes, seeds
# 100-411, score = min(omega, 1) - 0.5 drops/min, one planner iteration per control step), then
# checked at 60 s on seeds 0 and 1. What made the difference is a far stronger In Hand pull across
# the palm (y): balls are lost over the pinky edge, which nothing blocks. Then, on seed 1 only
# (60, 200 and 300 s): 2 planner iterations per control step instead of 1 (the real-time planner
# on 2 cores runs ~5 anyway), which sped every axis up (300 s: +x 1.26, -y 1.74, -z 1.18 rad/s,
# no drops), and with it In Hand y raised to 1e6 about +y (TUNED_WEIGHTS otherwise; 2e4: 2.0
# drops/min) and to 1e5 about +z (2.6e4: 0.6 drops/min). About -x: 4 iterations and Orientation
# 120 instead of 241 (240 s, seeds 1 and 2: 1.86 and 1.69 rad/s, no drops; 3 iterations, 241:
# 0.68 at 300 s on seed 1, stalling after 200 s; 3 iterations, 120: 0.33 at 600 s on seed 0).
# About +y: sigma 0.2 and 4 iterations instead of 0.1 and 2 (300 s, seeds 1 and 2: 1.15 and 1.18
# rad/s, 0 and 0.2 drops/min; 3 iterations: 0.97 and 1.01; sigma 0.1, 2 iterations at 60 s: 0.58
# and 0.63, and 0.50 at 600 s on seed 0).
AXIS_TUNING: dict[str, AxisTuning] = {
    "+x": AxisTuning(_tuned((30175.3, 319824.5, 2897.2), 93.0, 16.1, 14.9), 0.2, 2),
    "-x": AxisTuning(_tuned((26456.7, 672199.8, 1728.9), 120.0, 14.8, 11.4), 0.185, 4),
    "+y": AxisTuning(_tuned((20000.0, 1000000.0, 1000.0), 20.0, 10.0, 10.0), 0.2, 4),
    "-y": AxisTuning(_tuned((6215.2, 1079889.5, 12366.4), 201.8, 10.7, 20.7), 0.331, 2),
    "+z": AxisTuning(_tuned((42084.0, 100000.0, 1967.0), 18.9, 7.3, 11.5), 0.182, 2),
    "-z": AxisTuning(_tuned((11085.0, 169457.0, 4375.0), 21.1, 30.6, 10.7), 0.127, 2),
}


def parse_axis(text: str) -> str:
    key = text.strip().lower()
    if key in ("x", "y", "z"):
        key = "+" + key
    if key not in AXES:
        raise TaskError(f"unknown axis {text!r}; choose from {', '.join(AXES)}")
    return key


class RollingTask(Task):
    name = "rolling"
    planner_defaults = PlannerConfig(order=0, num_knots=5, num_samples=10, horizon=25, sigma=0.1)
    default_cost = CostConfig(weights=TUNED_WEIGHTS, norms={"in_hand": NormChoice(name="quadratic")})

    def __init__(
        self,
        scene: Scene,
        cost: CostConfig | None = None,
        axis: str = "-y",
        in_hand_point: Sequence[float] | None = None,
    ) -> None:
        default_cost, self.planner_defaults = self.defaults_for(axis=axis)
        super().__init__(scene, cost or default_cost, in_hand_point)
        self.axis_name = parse_axis(axis)
        self.axis = AXES[self.axis_name]
        self._lead = axis_angle_quat(self.axis, LEAD_ANGLE)

    @classmethod
    def defaults_for(cls, axis: str = "-y", **options: object) -> tuple[CostConfig, PlannerConfig]:
        tuned = AXIS_TUNING[parse_axis(axis)]
        cost = cls.default_cost.model_copy(update={"weights": tuned.weights})
        planner = cls.planner_defaults.model_copy(update={"sigma": tuned.sigma, "iterations": tuned.iterations})
        return cost, planner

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
