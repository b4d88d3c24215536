"""Ball flipping: toss the ball about 15 cm above the palm and catch it, over and over.

Two variants: the hand alone on its 20-degree mount, and the hand on a Panda arm (joints 4 and 6
actuated) with a target band of 8-12 cm.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from dexmpc.cost.weights import CostConfig, Weights
from dexmpc.models.p0_params import ACTUATOR_NAMES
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


# Our flipping defaults (the hand alone), measured against the paper's (600 s, seed 0: 3.9 cm,
# 1.8 flips/min, 50.6 drops/min). With independent planner noise no In Hand y value flipped more
# than ~2 times a minute (y 5e4 with sigma 0.6: 12.5 cm, 1.6 flips/min, 3.8 drops/min). With
# noise shared across the fingers (FlippingTask.planner_defaults) the planner flicks; then In Hand
# (3000, 2e5, 0) keeps the ball over the palm (most drops go over the fingertips and side edges)
# and Height keeps it flipping: 900 with a 0.4-s horizon (600 s, seed 0: 11.6 cm, 51.4 flips/min,
# 5.4 drops/min; with FLIP_IN_HAND_POINT, below, 11.5 cm, 46.4, 3.1), now 2000 with the 0.5-s
# horizon and 18-cm target of FlippingTask (Height 1500 there: 34-40 flips/min). See the README.
TUNED_FLIP_WEIGHTS = PAPER_FLIP_WEIGHTS.model_copy(update={"in_hand": (3000.0, 200000.0, 0.0), "height": 2000.0})

# Flat Hand's target for flipping: finger MCP hinges at 0.2 rad, all else straight. Fully flat
# fingers on the fingertips-down mount let the ball roll off the tips, and a flick from them throws
# it forward off the hand; from this tray a full MCP flick sends it up ~14 cm and back onto the palm.
TRAY_POSE = np.array([0.0, 0.0, 0.0, 0.2, 0.0, 0.2, 0.0, 0.2, 0.0, 0.2, 0.0])

# Where In Hand pulls the ball when flipping: 2 cm wristward of the palm's optimal point. Most
# drops are balls that land on the fingers and roll off the tips of the fingertips-down hand;
# aiming the throws back halves them (60-120 s, seeds 1-4, means: 2.75 drops/min against 6.4, 53
# flips/min against 52, 10.8 cm flips against 12.4; 3 cm on seeds 1-2: 2 drops/min, 48.5 flips/min).
FLIP_IN_HAND_POINT = np.array([-0.02, 0.0, 0.0])


class FlippingTask(Task):
    name = "flipping"
    # Table I's O, S; 90 % of the noise variance shared by all actuators (a flick moves four MCPs
    # together, which independent samples almost never do), sigma 0.6 (a full flick in one draw),
    # a 0.5-s horizon (sees a whole flight and the landing; 0.25 s throws the ball off the
    # fingertips), K = 20 (with K = 10, In Hand x 2000 and Height 600, seeds 1-2 at 60 s: 10.6 cm,
    # 48 flips/min, 6 drops/min; K = 20: 12.5, 57.5, 4). A 0.5-s horizon with Height 900 only hops
    # the ball; with Height 2000 and an 18-cm target it drops about half as often as the 0.4-s one
    # (seeds 1-4, 60-120 s, means: 1.5 drops/min against 2.75, 57.5 flips/min against 53, 10.75 cm
    # against 10.8). 3 iterations per control step, not 2: seed 1 over 600 s 11.2 cm, 60.4
    # flips/min, 0.6 drops/min against 10.2, 57.5, 1.8 (seeds 1-4 at 120 s: 1.1 drops/min against
    # 1.25), for about 1.5x the planning time. See the README.
    planner_defaults = PlannerConfig(
        order=0, num_knots=5, num_samples=20, horizon=50, sigma=0.6, iterations=3, noise_correlation=0.9
    )
    default_cost = CostConfig(weights=TUNED_FLIP_WEIGHTS)
    default_target_height = 0.18
    drop_distance = None  # in flight the ball is far from the palm without being lost
    flat_pose: ClassVar[np.ndarray] = TRAY_POSE
    in_hand_point: ClassVar[np.ndarray] = FLIP_IN_HAND_POINT

    def __init__(
        self,
        scene: Scene,
        cost: CostConfig | None = None,
        target_height: float | None = None,
        in_hand_point: Sequence[float] | None = None,
    ) -> None:
        super().__init__(scene, cost, in_hand_point)
        self.target_height = float(self.default_target_height if target_height is None else target_height)
        self.targets.height = self.target_height

    def metrics(self, log: EpisodeLog, duration: float) -> dict[str, float]:
        data = log.array()
        heights = self.scene.sensor(data, "ball_pos")[:, 2] if len(data) else np.zeros(0)
        return flip_metrics(np.asarray(log.times), heights, log.drop_times, duration)

    def describe(self) -> dict:
        return {**super().describe(), "target_height_m": self.target_height}


# The four fingers' actuators (MCP and PIP of index to pinky): the arm's flick draws them together.
FINGER_ACTUATORS = tuple(i for i, name in enumerate(ACTUATOR_NAMES) if not name.startswith("thumb"))


class FlippingArmTask(FlippingTask):
    """Flipping with the hand on a Panda arm; the tray, wristward In Hand point and 18-cm Height
    target of the hand alone, with a far stiffer In Hand x (the paper's band is 8-12 cm)."""

    name = "flipping_arm"
    # Table I's O, S, K; like the hand alone, 90 % shared noise, sigma 0.6 and a 0.5-s horizon;
    # 3 iterations per control step (2: 60-120 s, seeds 1-4, means 7.7 cm, 115 flips/min, 7.75
    # drops/min; 3: 8.4 cm, 106, 7.5; the band starts at 8 cm); the shared draw moves the four
    # fingers only, so the thumb and the arm no longer swing with every flick (same seeds: 9.0 cm,
    # 106 flips/min, 5.25 drops/min). See the README.
    planner_defaults = PlannerConfig(
        order=2,
        num_knots=8,
        num_samples=10,
        horizon=50,
        sigma=0.6,
        iterations=3,
        noise_correlation=0.9,
        shared_noise_actuators=FINGER_ACTUATORS,
    )
    # the paper's arm weights with the hand's Height (2000) and In Hand x 25000: on the arm a
    # weaker x pull lets the flicks fling the ball along the fingers and off (x 3000 with the hand's
    # planner: 13-16 cm flights, 24-33 flips/min, 11-13 drops/min; 18000: 9.5 drops/min)
    default_cost = CostConfig(
        weights=PAPER_ARM_FLIP_WEIGHTS.model_copy(update={"in_hand": (25000.0, 200000.0, 0.0), "height": 2000.0})
    )
    scene_overrides: ClassVar[dict] = {"arm": True}
