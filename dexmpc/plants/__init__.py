"""Plants: what the controller acts on and observes (issue 17). A plant is not the planner's
model: `SimPlant` simulates the planner's own model (the default); twin plants, sensed plants
and the real hand come next behind the same `Plant` interface."""

from dexmpc.plants.base import Observation, Plant
from dexmpc.plants.sim import PlantDiverged, SimPlant

__all__ = ["Observation", "Plant", "PlantDiverged", "SimPlant"]
