"""``--feedback full``: the planner plans from the plant's whole state, as if it were measured."""

from __future__ import annotations

import mujoco

from dexmpc.estimation.base import Estimate, Estimator
from dexmpc.estimation.injection import write_measured_state
from dexmpc.models.scene import Scene
from dexmpc.planners.rollout_backend import get_state
from dexmpc.plants.base import Observation


class FullStateEstimator(Estimator):
    """The plant's true state: taken as it is from a plant of the planner's own model, otherwise
    rebuilt in the planner's model from the plant's sensors (matched by name)."""

    name = "full"

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.data = mujoco.MjData(scene.model)

    def reset(self, time: float) -> None:
        pass  # nothing carried between steps

    def estimate(self, obs: Observation) -> Estimate:
        if obs.state is not None:
            return Estimate(obs.time, obs.state, obs.sensordata, obs.time)
        if obs.sensordata is None:
            raise ValueError("full-state feedback needs a plant that reports its state or its sensors")
        write_measured_state(self.scene, self.data, obs.sensordata, obs.time)
        return Estimate(obs.time, get_state(self.scene.model, self.data), self.data.sensordata.copy(), obs.time)
