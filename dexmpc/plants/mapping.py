"""Between two models of the hand: sensors matched by name, never by raw index.

The authors' MJCF carries 16 sensors of its own ahead of the ones the scene adds, so a plant on it
has a different `sensordata` layout from the planner's model; `SensorMap` reads the plant's array in
the planner's layout. Positions pass through unchanged (each model measures the ball in its own
hand frame, at its own palm point): where the models disagree about the palm, that is mismatch.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dexmpc.models.official import ModelLoadError


class ModelMismatch(ModelLoadError):
    """The plant's model lacks what the planner's model needs from it (one-line message)."""


class SensorMap:
    """`SensorMap(plant_model, planner_model)(sensordata)`: the plant's sensor values in the planner
    model's layout, each planner sensor filled from the plant sensor of the same name."""

    def __init__(self, source: mujoco.MjModel, target: mujoco.MjModel) -> None:
        source_names = {source.sensor(i).name: i for i in range(source.nsensor)}
        index: list[int] = []
        missing = []
        for i in range(target.nsensor):
            sensor = target.sensor(i)
            j = source_names.get(sensor.name)
            if j is None:
                missing.append(sensor.name)
                continue
            if int(source.sensor_dim[j]) != int(sensor.dim[0]):
                raise ModelMismatch(
                    f"sensor {sensor.name!r} has {int(source.sensor_dim[j])} values in the plant's model "
                    f"but {int(sensor.dim[0])} in the planner's"
                )
            start = int(source.sensor_adr[j])
            index.extend(range(start, start + int(sensor.dim[0])))
        if missing:
            raise ModelMismatch(f"the plant's model lacks the sensor(s) {', '.join(missing)}")
        self.index = np.array(index, dtype=int)
        # the same layout (a plant of the planner's own model): pass arrays through as they are
        self.identity = source.nsensordata == target.nsensordata and bool(
            np.array_equal(self.index, np.arange(target.nsensordata))
        )

    def __call__(self, sensordata: np.ndarray) -> np.ndarray:
        if self.identity:
            return sensordata.copy()
        return sensordata[..., self.index]
