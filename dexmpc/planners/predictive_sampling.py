"""Predictive Sampling (Howell et al. 2022), as in MuJoCo MPC and the paper.

Each iteration: re-time the nominal spline to now (knots at now + k * H / (S - 1), values taken
from the previous nominal), draw K - 1 candidates knots + sigma * (half the control range) * N(0, 1)
(mjpc's scaling; optionally part of each knot's noise shared by all actuators, see
`noise_correlation`), clamp to the control limits, keep the un-noised nominal as candidate 0, roll all
K out for T steps from the current state, and make the lowest-cost candidate the new nominal.
Candidates whose rollout diverges (non-finite or exploding state) cost +inf and are never chosen.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from dexmpc.planners import spline
from dexmpc.planners.rollout_backend import RolloutBackend

# cost of a candidate trajectory batch: sensordata (K, T, ns) -> (K,)
CostFn = Callable[[np.ndarray], np.ndarray]

DIVERGED_STATE = 1e4  # |state| beyond this counts as a blown-up simulation


class PlannerConfig(BaseModel):
    """Table I parameters: spline order O, knots S, candidates K, horizon T (steps), noise sigma;
    plus how many planner iterations lock-step runs per control period (see `iterations`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    order: int = Field(0, ge=0, le=3, description="spline order O: 0 zero-order hold .. 3 cubic")
    num_knots: int = Field(5, ge=1, le=64, description="spline knots S")
    num_samples: int = Field(10, ge=1, le=4096, description="candidates K (the nominal + K-1 samples)")
    horizon: int = Field(25, ge=1, le=2000, description="rollout steps T")
    sigma: float = Field(0.1, ge=0.0, le=10.0, description="noise, x half the control range")
    # Lock-step planner iterations per 1/30 s control period. MuJoCo MPC (and our real-time mode)
    # iterates as fast as it can, several times per control period (real-time mode here: ~5 for
    # K=10, T=25 on 2 cores), so 1 understates what a real-time planner does; Table I says nothing.
    iterations: int = Field(1, ge=1, le=64, description="lock-step planner iterations per 1/30 s control period")
    # Fraction rho of each knot's noise variance shared by all actuators: noise = sqrt(1 - rho) *
    # independent + sqrt(rho) * one common N(0, 1) per candidate and knot, so every actuator's
    # marginal noise is unchanged. 0 is mjpc's independent noise. Why: a motion that needs many
    # actuators to move together (a four-finger flick) is almost never drawn independently.
    noise_correlation: float = Field(
        0.0, ge=0.0, lt=1.0, description="share of the noise variance drawn in common by the shared actuators"
    )
    # Which actuators (indices) take part in the shared draw; None: all. The others keep their
    # independent noise (e.g. a flick of the four fingers without the thumb swinging with it).
    shared_noise_actuators: tuple[Annotated[int, Field(ge=0)], ...] | None = Field(
        None, description="actuators in the shared draw (indices; None: all)"
    )

    @field_validator("shared_noise_actuators")
    @classmethod
    def _unique(cls, value: tuple[int, ...] | None) -> tuple[int, ...] | None:
        if value is not None and len(set(value)) != len(value):
            raise ValueError("actuator indices must be unique")
        return value


@dataclass
class PlanResult:
    costs: np.ndarray  # (K,)
    best: int
    best_sensordata: np.ndarray  # (T, ns)


class PredictiveSampling:
    def __init__(
        self,
        config: PlannerConfig,
        backend: RolloutBackend,
        ctrl_low: np.ndarray,
        ctrl_high: np.ndarray,
        seed: int = 0,
    ) -> None:
        self.config = config
        self.backend = backend
        self.low = np.asarray(ctrl_low, dtype=float)
        self.high = np.asarray(ctrl_high, dtype=float)
        self.noise_scale = config.sigma * 0.5 * (self.high - self.low)
        self.dt = backend.model.opt.timestep
        self.span = config.horizon * self.dt
        self.rng = np.random.default_rng(seed)
        shared = config.shared_noise_actuators
        if shared is not None and any(i >= self.low.size for i in shared):
            raise ValueError(f"shared_noise_actuators {list(shared)}: there are only {self.low.size} actuators")
        self._shared = slice(None) if shared is None else np.array(shared, dtype=int)
        # (knot times (S,), knot values (S, nu)), swapped as one object so a thread reading the
        # action never sees new times with old values
        self.nominal: tuple[np.ndarray, np.ndarray] = (
            np.zeros(config.num_knots),
            np.zeros((config.num_knots, self.low.size)),
        )

    @property
    def knot_times(self) -> np.ndarray:
        return self.nominal[0]

    @property
    def knots(self) -> np.ndarray:
        return self.nominal[1]

    def reset(self, ctrl: np.ndarray, time: float = 0.0) -> None:
        """Nominal = hold `ctrl` over the whole horizon starting at `time`."""
        knots = np.tile(np.clip(ctrl, self.low, self.high), (self.config.num_knots, 1))
        self.nominal = (self._knot_times(time), knots)

    def _knot_times(self, now: float) -> np.ndarray:
        s = self.config.num_knots
        return now + (np.arange(s) * self.span / (s - 1) if s > 1 else np.zeros(1))

    def action(self, time: float) -> np.ndarray:
        """The nominal's control at `time`."""
        knot_times, knots = self.nominal
        return spline.evaluate(knot_times, knots[None], np.array([time]), self.config.order)[0, 0]

    def sample(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Re-timed knot times (S,) and candidate knots (K, S, nu); candidate 0 is the nominal."""
        cfg = self.config
        times = self._knot_times(now)
        knot_times, knots = self.nominal
        nominal = spline.evaluate(knot_times, knots[None], times, cfg.order)[0]
        noise = self.rng.standard_normal((cfg.num_samples - 1, cfg.num_knots, self.low.size))
        if cfg.noise_correlation > 0:  # drawn only when used, so rho = 0 keeps mjpc's random stream
            shared = self.rng.standard_normal((cfg.num_samples - 1, cfg.num_knots, 1))
            rho = cfg.noise_correlation
            noise[..., self._shared] = np.sqrt(1.0 - rho) * noise[..., self._shared] + np.sqrt(rho) * shared
        candidates = np.concatenate([nominal[None], nominal[None] + noise * self.noise_scale])
        np.clip(candidates, self.low, self.high, out=candidates)
        return times, candidates

    def iterate(self, state: np.ndarray, now: float, cost: CostFn) -> PlanResult:
        """One planning iteration from `state` at time `now`; updates the nominal."""
        cfg = self.config
        times, candidates = self.sample(now)
        steps = now + np.arange(cfg.horizon) * self.dt
        controls = spline.evaluate(times, candidates, steps, cfg.order)
        states, sensordata = self.backend.run(state, controls)
        costs = np.asarray(cost(sensordata), dtype=float)
        # column 0 of a full-physics state is the time
        bad = ~np.isfinite(costs) | ~np.all(np.abs(states[..., 1:]) < DIVERGED_STATE, axis=(1, 2))
        costs[bad] = np.inf
        best = int(np.argmin(costs))
        # if everything diverged, keep the re-timed nominal
        self.nominal = (times, candidates[best] if np.isfinite(costs[best]) else candidates[0])
        return PlanResult(costs=costs, best=best, best_sensordata=sensordata[best].copy())
