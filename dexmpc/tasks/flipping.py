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
from dexmpc.tasks.base import FLAT_POSE, EpisodeLog, Task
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


# Our flipping defaults (the hand alone), measured against the paper's (600 s, seed 0: 3.9 cm,
# 1.8 flips/min, 50.6 drops/min): In Hand y raised 500 -> 50000 (most drops go over the side
# edges), sigma 0.6 instead of Table I's 0.2 (with 0.2 the knots creep and a full finger flick is
# never sampled) and the Flat Hand target a shallow tray (TRAY_POSE). 600 s, seed 0: 12.5 cm,
# 1.6 flips/min, 3.8 drops/min (In Hand y 5000: 9.7 cm, 2.3, 15.3; y chosen on seed 1 among 5e3,
# 5e4, 2e5). The paper's set: examples/weights/flipping_paper.toml with --sigma 0.2.
TUNED_FLIP_WEIGHTS = PAPER_FLIP_WEIGHTS.model_copy(update={"in_hand": (500.0, 50000.0, 0.0)})

# Flat Hand's target for flipping: finger MCP hinges at 0.2 rad, all else straight. Fully flat
# fingers on the fingertips-down mount let the ball roll off the tips, and a flick from them throws
# it forward off the hand; from this tray a full MCP flick sends it up ~14 cm and back onto the palm.
TRAY_POSE = np.array([0.0, 0.0, 0.0, 0.2, 0.0, 0.2, 0.0, 0.2, 0.0, 0.2, 0.0])


class FlippingTask(Task):
    name = "flipping"
    planner_defaults = PlannerConfig(order=0, num_knots=5, num_samples=10, horizon=25, sigma=0.6)
    default_cost = CostConfig(weights=TUNED_FLIP_WEIGHTS)
    default_target_height = 0.15
    drop_distance = None  # in flight the ball is far from the palm without being lost
    flat_pose: ClassVar[np.ndarray] = TRAY_POSE

    def __init__(self, scene: Scene, cost: CostConfig | None = None, target_height: float | None = None) -> None:
        super().__init__(scene, cost)
        self.target_height = float(self.default_target_height if target_height is None else target_height)
        self.targets.height = self.target_height
        self.targets.flat_pose = self.flat_pose.copy()

    def metrics(self, log: EpisodeLog, duration: float) -> dict[str, float]:
        data = log.array()
        heights = self.scene.sensor(data, "ball_pos")[:, 2] if len(data) else np.zeros(0)
        return flip_metrics(np.asarray(log.times), heights, log.drop_times, duration)

    def describe(self) -> dict:
        return {"target_height_m": self.target_height}


class FlippingArmTask(FlippingTask):
    """Flipping with the hand on a Panda arm; the target is the middle of the paper's 8-12 cm band."""

    name = "flipping_arm"
    # Table I's O, S, K, T; sigma 0.2 instead of 0.1 and 3 planner iterations per control step
    # (chosen on seeds 1-2 over 20 s: 3-15 drops/min instead of 57-81). 600 s, seed 0: 3.9 cm,
    # 5 flips/min, 7.7 drops/min; with Table I's sigma 0.1 and one iteration: 4.8 cm, 0.4, 33.
    planner_defaults = PlannerConfig(order=2, num_knots=8, num_samples=10, horizon=25, sigma=0.2, iterations=3)
    default_cost = CostConfig(weights=PAPER_ARM_FLIP_WEIGHTS)
    default_target_height = 0.10
    scene_overrides: ClassVar[dict] = {"arm": True}
    # on the arm the tray and a stronger side pull did not help (30 s: more drops): the paper's flat hand
    flat_pose: ClassVar[np.ndarray] = FLAT_POSE
