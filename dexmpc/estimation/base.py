"""The estimator interface and what it hands the planner."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from dexmpc.plants.base import Observation


@dataclass(frozen=True)
class Estimate:
    """The planner model's state at `time` (get_state layout) and its sensors (planner layout,
    what a task's targets read); `measured_at`: the capture time of the newest measurement behind
    it (time - measured_at is the observation's age; NaN when there is none yet)."""

    time: float
    state: np.ndarray
    sensordata: np.ndarray
    measured_at: float


class Estimator(ABC):
    """Turns the plant's observations into the planner's state, once per control step."""

    name = "estimator"

    @abstractmethod
    def reset(self, time: float) -> None:
        """Start over at plant time `time` (a new episode, the plant re-posed; a ball put back: `restart_ball`)."""

    def restart_ball(self, time: float) -> None:
        """The ball was put back on the palm by hand (after a drop): what is known of the ball starts
        over at plant time `time`; the hand did not move. By default, `reset`."""
        self.reset(time)

    def apply(self, ctrl: np.ndarray) -> None:  # noqa: B027 (optional hook)
        """The command just sent to the plant (an estimator that simulates alongside uses it)."""

    @abstractmethod
    def estimate(self, obs: Observation) -> Estimate:
        """The planner's state at obs.time."""

    def describe(self) -> dict:
        """What the run JSON records of this estimator (under config.plant.feedback)."""
        return {"name": self.name}
