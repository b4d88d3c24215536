"""Plants: what the controller acts on and observes (issue 17). A plant is not the planner's
model: `SimPlant` simulates the planner's own model (the default) or a twin (dexmpc/plants/twin.py:
the authors' MJCF, or ours with perturbed physics), optionally with motion-capture markers; the
real hand comes next behind the same `Plant` interface."""

from dexmpc.plants.base import Observation, Plant
from dexmpc.plants.sim import PlantDiverged, SimPlant

__all__ = ["Observation", "Plant", "PlantDiverged", "SimPlant"]
