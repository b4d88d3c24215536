"""Ball flipping: toss the ball about 15 cm above the palm and catch it, over and over.

Two variants: the hand alone on its 20-degree mount, and the hand on a Panda arm (joints 4 and 6
actuated) with a target band of 8-12 cm.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from dexmpc.cost.weights import CostConfig, Weights
from dexmpc.models.scene import Scene
from dexmpc.planners.predictive_sampling import PlannerConfig
from dexmpc.tasks.base import EpisodeLog, Task
from dexmpc.tasks.flip_metrics import flip_metrics

# The paper's exhaustive-search flipping weights (Section IV-A).
PAPER_FLIP_WEIGHTS = Weights(
    in_hand=(500, 500, 0),
    orientation=0,
    linear_velocity=(40, 80, -120),
    height=140,
    flat_hand=20,
    hold_ball=0,
    faive_actuator=0.1,
)

PAPER_ARM_FLIP_WEIGHTS = Weights(
    in_hand=(750, 750, 0),
    orientation=0,
    linear_velocity=(0, 0, -5),
    height=10,
    flat_hand=20,
    hold_ball=0,
    faive_actuator=0.1,
    panda_actuator=20,
)


class FlippingTask(Task):
    name = "flipping"
    planner_defaults = PlannerConfig(order=0, num_knots=5, num_samples=10, horizon=25, sigma=0.2)
    default_cost = CostConfig(weights=PAPER_FLIP_WEIGHTS)
    default_target_height = 0.15
    drop_distance = None  # in flight the ball is far from the palm without being lost

    def __init__(self, scene: Scene, cost: CostConfig | None = None, target_height: float | None = None) -> None:
        super().__init__(scene, cost)
        self.target_height = float(self.default_target_height if target_height is None else target_height)
        self.targets.height = self.target_height

    def metrics(self, log: EpisodeLog, duration: float) -> dict[str, float]:
        data = log.array()
        heights = self.scene.sensor(data, "ball_pos")[:, 2] if len(data) else np.zeros(0)
        return flip_metrics(np.asarray(log.times), heights, log.drop_times, duration)

    def describe(self) -> dict:
        return {"target_height_m": self.target_height}


class FlippingArmTask(FlippingTask):
    """Flipping with the hand on a Panda arm; the target is the middle of the paper's 8-12 cm band."""

    name = "flipping_arm"
    planner_defaults = PlannerConfig(order=2, num_knots=8, num_samples=10, horizon=25, sigma=0.1)
    default_cost = CostConfig(weights=PAPER_ARM_FLIP_WEIGHTS)
    default_target_height = 0.10
    scene_overrides: ClassVar[dict] = {"arm": True}
