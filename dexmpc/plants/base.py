"""The plant interface the closed loop talks to: reset, apply a command, advance in time, observe."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from dexmpc.sensing.markers import MarkerFrame


@dataclass(frozen=True)
class Observation:
    """What the plant reports at `time` (s, simulated or wall-clock).

    `state`: the true simulator state (as rollout_backend.get_state packs it: time, qpos, qvel,
    act), only from a plant that simulates the planner's own model. `sensordata`: a simulated
    plant's true sensors in the planner model's layout (matched by name): what the metrics, the
    full-state estimator and the drop check read, never the paper's sensing. `markers`: the
    motion-capture frames that arrived since the last observation (dexmpc/sensing/markers.py),
    from a plant that has markers. `tendon_lengths`: the hand's flexor lengths (m, one per hand
    actuator, dexmpc/hardware/tendons.py) as a tendon-driven hand's motor encoders give them, from a
    plant asked for them. What a plant cannot give is None (or no frames)."""

    time: float
    state: np.ndarray | None = None
    sensordata: np.ndarray | None = None
    markers: tuple[MarkerFrame, ...] = ()
    tendon_lengths: np.ndarray | None = None


class ScenarioUnavailable(RuntimeError):
    """A scenario action asked of a plant that runs none; the message is one line."""


class Plant(ABC):
    """What the controller acts on. The closed loop only resets, commands, advances and observes it;
    scenario hooks (re-placing a dropped ball, a task's throws) are for plants that can run them."""

    # True for a simulation of the planner's own model: its observations carry the exact state
    reports_state: bool = False

    @abstractmethod
    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode: the hand in its initial pose, the ball in place; `rng` draws the
        scenario's randomness for the whole episode."""

    @abstractmethod
    def apply(self, ctrl: np.ndarray) -> None:
        """Command the actuators (held until the next apply)."""

    @abstractmethod
    def advance_to(self, t: float) -> bool:
        """Let the plant run until time `t`. True when it had to be restarted on the way (the
        controller then restarts its plan from the initial commands)."""

    def reached(self, t: float) -> float:
        """The plant time `advance_to(t)` stops at, so a command sent then acts from it: `t` for a
        plant on a continuous clock (a physical hand); a simulation stops on its step grid."""
        return t

    @abstractmethod
    def observe(self) -> Observation:
        """The plant now, time-stamped."""

    @property
    @abstractmethod
    def time(self) -> float:
        """The plant's clock (s)."""

    @property
    def divergences(self) -> int:
        """How often the plant had to be restarted this episode."""
        return 0

    def replace_ball(self) -> None:  # noqa: B027 (optional hook)
        """Put a dropped ball back in the palm; a plant that cannot leaves it where it is."""

    def scenario_step(self) -> str:
        """Run the scenario's hook after a control period (e.g. the next throw). Returns
        "continue", "reset" (the plant was re-posed: restart the plan) or "stop"."""
        return "continue"

    def scenario_action(self, name: str) -> str:
        """Run the scenario's action `name` now (catching: "throw"); returns as scenario_step does.
        A plant without a simulated scenario (a physical hand) cannot: ScenarioUnavailable."""
        raise ScenarioUnavailable(f"{type(self).__name__} runs no simulated scenario: no {name!r} here")

    def describe(self) -> dict:
        """What the run JSON records of this plant (config.plant)."""
        return {"name": type(self).__name__}

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Release what the plant holds."""
