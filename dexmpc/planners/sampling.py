"""What every sampling planner shares: a spline plan, re-timed to now, K candidates rolled out, costed.

Each iteration: re-time the nominal spline to now (knots at now + k * H / (S - 1), values taken
from the previous nominal), let the algorithm draw K candidate knot sets around it
(`sample_knots`), clamp them to the control limits, roll all K out for T steps from the current
state, cost each with the objective it is given (candidates whose rollout diverges, non-finite or
exploding state, cost +inf), and let the algorithm make the new nominal from the candidates and
their costs (`update`). The action at a time is the nominal's value there, or before the
nominal's first knot the value of the plan it replaced (a real-time plan made for a later start
and ready early leaves the sends before that start as its prediction assumed). With a plan library
(planners/library.py), the last candidates are the library's plans for the nearest states instead.

An algorithm (Predictive Sampling, MPPI, CEM: one file each) supplies only `sample_knots` and
`update`, plus `reset_params` / `retime_params` if it keeps a distribution beside the nominal;
the split follows hydrax's sample_knots / update_params.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from dexmpc.models.variations import ModelVariants, check_ranges, parse_ranges
from dexmpc.planners import spline
from dexmpc.planners.library import LibraryError, PlanLibrary, load_library, state_key
from dexmpc.planners.risk import aggregate
from dexmpc.planners.rollout_backend import RolloutBackend

# cost of a candidate trajectory batch: sensordata (K, T, ns) -> (K,)
CostFn = Callable[[np.ndarray], np.ndarray]
Plan = tuple[np.ndarray, np.ndarray]  # a spline plan: knot times (S,), knot values (S, nu)

DIVERGED_STATE = 1e4  # |state| beyond this counts as a blown-up simulation
MAX_LOOKAHEAD_S = 0.5  # the furthest a real-time run predicts its estimate ahead (`predict`)


class SamplingConfig(BaseModel):
    """Table I parameters every sampling planner has: spline order O, knots S, candidates K,
    horizon T (steps), noise sigma; how many iterations lock-step runs per control period; and
    the shared part of the noise. Each algorithm's config adds its own parameters and its `name`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field("", description="the planner: ps, mppi or cem")
    order: int = Field(0, ge=0, le=3, description="spline order O: 0 zero-order hold .. 3 cubic")
    num_knots: int = Field(5, ge=1, le=64, description="spline knots S")
    num_samples: int = Field(10, ge=1, le=4096, description="candidates K (the nominal + K-1 samples)")
    horizon: int = Field(25, ge=1, le=2000, description="rollout steps T")
    sigma: float = Field(0.1, ge=0.0, le=10.0, description="noise, x half the control range (cem: its starting std)")
    # Lock-step planner iterations per 1/30 s control period. MuJoCo MPC (and our real-time mode)
    # iterates as fast as it can, several times per control period (real-time mode here: ~5 for
    # K=10, T=25 on 2 cores), so 1 understates what a real-time planner does; Table I says nothing.
    iterations: int = Field(1, ge=1, le=64, description="lock-step planner iterations per 1/30 s control period")
    # The plant holds each action the control loop sends (30 Hz) while a rollout steps every 10
    # ms: on, the rollouts hold the spline's value at each send too, so a candidate is costed on
    # the controls the plant will get (the loop passes its send times to `iterate`).
    hold_sends: bool = Field(
        False, description="rollouts hold each sent control until the next send, as the plant does"
    )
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

    # Randomized rollouts (docs/robust.md): every candidate rolled out on `variants` copies of the
    # model whose parameters are drawn from `vary` ({name: (low, high)}, dexmpc/models/variations.py),
    # its cost over them aggregated by `risk`. 1 variant: the planner's own model only, as before.
    variants: int = Field(1, ge=1, le=64, description="model variants R each candidate is rolled out on")
    vary: dict[str, tuple[float, float]] = Field(
        default_factory=dict, description="parameter ranges the variants are drawn from (name: [low, high])"
    )
    risk: Literal["mean", "worst", "cvar", "exponential"] = Field(
        "mean", description="how a candidate's costs on the variants make its cost"
    )
    risk_alpha: float = Field(0.25, gt=0.0, le=1.0, description="cvar: the share of worst variants averaged")
    risk_aversion: float = Field(1e-3, gt=0.0, le=1e6, description="exponential: kappa, in 1 / cost units")
    redraw_variants: bool = Field(False, description="draw new variants every planner iteration (else once)")
    nominal_variant: bool = Field(True, description="variant 0 is the planner's own model, unvaried")

    # A plan library (planners/library.py): each iteration the last `library_candidates` candidates
    # are the plans a full-budget lock-step run made from the states nearest this one.
    library: str | None = Field(
        None, description="plan library file (.npz, `dexmpc library build`) to seed candidates from"
    )
    library_candidates: int = Field(
        0, ge=0, le=4096, description="candidates that come from the plan library each iteration (0: none)"
    )

    def describe(self) -> tuple[str, str]:
        """(the planner's name, how it turns the candidates' costs into the action it sends), in
        plain words for people and for a vision-language model's prompt (the adapt loop)."""
        raise NotImplementedError(f"planner {self.name!r} has no description")

    @field_validator("vary", mode="before")
    @classmethod
    def _ranges(cls, value: object) -> object:
        if isinstance(value, str):
            return parse_ranges(value)
        if isinstance(value, dict):
            return check_ranges(value)
        return value

    @model_validator(mode="after")
    def _variants_vary(self) -> SamplingConfig:
        if self.vary and self.variants == 1 and self.nominal_variant:
            raise ValueError("vary needs variants > 1 (variant 0 is the planner's own model)")
        if self.variants > 1 and not self.vary:
            raise ValueError(f"variants={self.variants} needs ranges to draw them from (vary)")
        if self.library_candidates and self.library is None:
            raise ValueError(f"library_candidates={self.library_candidates} needs a plan library (library)")
        if self.library_candidates >= self.num_samples:
            raise ValueError(
                f"library_candidates={self.library_candidates} must be below num_samples={self.num_samples} "
                "(candidate 0 is the nominal)"
            )
        return self

    @field_validator("shared_noise_actuators")
    @classmethod
    def _unique(cls, value: tuple[int, ...] | None) -> tuple[int, ...] | None:
        if value is not None and len(set(value)) != len(value):
            raise ValueError("actuator indices must be unique")
        return value


@dataclass
class PlanResult:
    costs: np.ndarray  # (K,)
    best: int  # the lowest-cost candidate (the new nominal itself for Predictive Sampling only)
    best_sensordata: np.ndarray  # (T, ns)


class SamplingPlanner(ABC):
    """The shared machinery; subclasses implement `sample_knots` and `update`."""

    config_type: ClassVar[type[SamplingConfig]] = SamplingConfig

    def __init__(
        self,
        config: SamplingConfig,
        backend: RolloutBackend,
        ctrl_low: np.ndarray,
        ctrl_high: np.ndarray,
        seed: int = 0,
    ) -> None:
        self.config = config
        self.backend = backend
        self.low = np.asarray(ctrl_low, dtype=float)
        self.high = np.asarray(ctrl_high, dtype=float)
        self.half_range = 0.5 * (self.high - self.low)
        self.noise_scale = config.sigma * self.half_range  # mjpc's scaling
        self.dt = backend.model.opt.timestep
        self.span = config.horizon * self.dt
        self.rng = np.random.default_rng(seed)
        # the knots' and the rollout steps' times after now, the same every iteration
        s = config.num_knots
        self._knot_offsets = np.arange(s) * self.span / (s - 1) if s > 1 else np.zeros(1)
        self._step_offsets = np.arange(config.horizon) * self.dt
        shared = config.shared_noise_actuators
        if shared is not None and any(i >= self.low.size for i in shared):
            raise ValueError(f"shared_noise_actuators {list(shared)}: there are only {self.low.size} actuators")
        self._shared = slice(None) if shared is None else np.array(shared, dtype=int)
        # (the plan the last iteration replaced or None, the nominal): each plan (knot times (S,),
        # knot values (S, nu)). Swapped as one object, so a thread reading the action never sees
        # new times with old values. The replaced plan stays in effect before the nominal's first
        # knot: real time plans from a predicted later start, and a plan may be ready before it.
        self._plans: tuple[Plan | None, Plan] = (None, (np.zeros(s), np.zeros((s, self.low.size))))
        self.library = None if not config.library_candidates else planner_library(config, backend.model)
        self.variants: ModelVariants | None = None
        if config.vary:
            self.variants = ModelVariants(
                backend.model, config.vary, config.variants, seed=seed + 101, include_nominal=config.nominal_variant
            )
        self.reset_params()

    # --- what an algorithm supplies -------------------------------------------------------------

    @abstractmethod
    def sample_knots(self, centre: np.ndarray) -> np.ndarray:
        """K candidate knot sets (K, S, nu), unclamped, from the re-timed nominal `centre` (S, nu)
        and the algorithm's parameters; candidate 0 should be `centre` itself."""

    @abstractmethod
    def update(self, candidates: np.ndarray, costs: np.ndarray) -> np.ndarray:
        """The new nominal knots (S, nu) from the clamped candidates (K, S, nu) and their costs
        (K,), +inf for diverged ones; candidates[0] is the re-timed nominal. May update the
        algorithm's own parameters."""

    def reset_params(self) -> None:  # noqa: B027 (optional hook: most algorithms keep only the nominal)
        """Start the algorithm's own parameters over (the nominal has just been reset)."""

    def retime_params(self, old_times: np.ndarray, new_times: np.ndarray) -> None:  # noqa: B027 (optional hook)
        """Move the algorithm's own per-knot parameters to the new knot times."""

    # --- shared ---------------------------------------------------------------------------------

    @property
    def nominal(self) -> Plan:
        """The newest plan: (knot times (S,), knot values (S, nu))."""
        return self._plans[1]

    @nominal.setter
    def nominal(self, plan: Plan) -> None:
        self._plans = (None, plan)

    @property
    def knot_times(self) -> np.ndarray:
        return self.nominal[0]

    @property
    def knots(self) -> np.ndarray:
        return self.nominal[1]

    def reset(self, ctrl: np.ndarray, time: float = 0.0) -> None:
        """Nominal = hold `ctrl` over the whole horizon starting at `time`; parameters start over."""
        knots = np.tile(np.clip(ctrl, self.low, self.high), (self.config.num_knots, 1))
        self.nominal = (self._knot_times(time), knots)
        self.reset_params()

    def _knot_times(self, now: float) -> np.ndarray:
        return now + self._knot_offsets

    def controls(self, times: np.ndarray) -> np.ndarray:
        """The plan in effect at `times` (T, nu): the nominal's controls, but before its first knot
        (a plan made for a later start and ready early) those of the nominal it replaced, which
        the predictions it was planned from assumed are still being sent."""
        times = np.asarray(times, dtype=float)
        replaced, (knot_times, knots) = self._plans
        values = spline.evaluate(knot_times, knots[None], times, self.config.order)[0]
        if replaced is not None:
            early = times < knot_times[0] - 1e-9
            if early.any():
                values[early] = spline.evaluate(replaced[0], replaced[1][None], times[early], self.config.order)[0]
        return values

    def action(self, time: float) -> np.ndarray:
        """The control the plan in effect gives at `time` (`controls`)."""
        return self.controls(np.array([time]))[0]

    def predict(
        self, state: np.ndarray, now: float, ahead: float, sends: np.ndarray | None = None
    ) -> tuple[np.ndarray, float]:
        """The state `ahead` seconds after `state` (at `now`) under the actions the plant is being
        sent while this plan is computed, and its time; one rollout. `sends`: the times (from
        `now` on) the plant gets a new action, each held until the next, as a control loop sends
        them; None: the plan in effect at every step. A prediction that does not stay finite
        gives back `state` and `now`."""
        steps = round(ahead / self.dt)
        if steps < 1:
            return state.copy(), now
        times = held_at_sends(now + np.arange(steps) * self.dt, sends)
        states, _ = self.backend.run(state, self.controls(times)[None])
        final = states[0, -1].copy()
        if not np.isfinite(final).all():
            return state.copy(), now
        return final, now + steps * self.dt

    def standard_noise(self, count: int) -> np.ndarray:
        """N(0, 1) draws (count, S, nu), with `noise_correlation` of each knot's variance shared by
        the shared actuators."""
        cfg = self.config
        noise = self.rng.standard_normal((count, cfg.num_knots, self.low.size))
        if cfg.noise_correlation > 0:  # drawn only when used, so rho = 0 keeps mjpc's random stream
            shared = self.rng.standard_normal((count, cfg.num_knots, 1))
            rho = cfg.noise_correlation
            noise[..., self._shared] = np.sqrt(1.0 - rho) * noise[..., self._shared] + np.sqrt(rho) * shared
        return noise

    def around(self, centre: np.ndarray, scale: np.ndarray) -> np.ndarray:
        """`centre` and K - 1 Gaussian samples centre + scale * noise (scale: (nu,) or (S, nu))."""
        noise = self.standard_noise(self.config.num_samples - 1)
        return np.concatenate([centre[None], centre[None] + noise * scale])

    def sample(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Re-timed knot times (S,) and clamped candidate knots (K, S, nu); candidate 0 is the nominal."""
        times = self._knot_times(now)
        centre = self.controls(times)
        self.retime_params(self.nominal[0], times)
        candidates = self.sample_knots(centre)
        np.clip(candidates, self.low, self.high, out=candidates)
        return times, candidates

    def iterate(self, state: np.ndarray, now: float, cost: CostFn, sends: np.ndarray | None = None) -> PlanResult:
        """One planning iteration from `state` at time `now`; updates the nominal. `sends`: as in
        `predict`, the rollouts hold each send's control; None: the spline at every step."""
        cfg = self.config
        times, candidates = self.sample(now)
        if self.library is not None:
            n = cfg.library_candidates
            plans = self.library.nearest(state_key(self.backend.model, state), n)
            candidates[-len(plans) :] = np.clip(plans, self.low, self.high)
        steps = held_at_sends(now + self._step_offsets, sends)
        controls = spline.evaluate(times, candidates, steps, cfg.order)
        if self.variants is None:
            states, sensordata = self.backend.run(state, controls)
            costs = _rollout_costs(cost, states, sensordata)
            best_sensordata = sensordata
        else:
            if cfg.redraw_variants:
                self.variants.draw()
            states, sensordata = self.backend.run_variants(state, controls, self.variants.models, self.variants.delays)
            k, r, t = states.shape[:3]
            flat = _rollout_costs(cost, states.reshape(k * r, t, -1), sensordata.reshape(k * r, t, -1))
            costs = aggregate(flat.reshape(k, r), cfg.risk, cfg.risk_alpha, cfg.risk_aversion)
            best_sensordata = sensordata[:, 0]  # the breakdown on variant 0 (the nominal model, by default)
        best = int(np.argmin(costs))
        self._plans = (self.nominal, (times, self.update(candidates, costs)))
        return PlanResult(costs=costs, best=best, best_sensordata=best_sensordata[best].copy())


def held_at_sends(times: np.ndarray, sends: np.ndarray | None) -> np.ndarray:
    """Each of `times` moved back to the latest of `sends` at or before it (the first send for
    earlier ones): where a control loop holds each send, the spline is evaluated there."""
    if sends is None or not len(sends):
        return times
    sends = np.sort(np.asarray(sends, dtype=float))
    return sends[np.clip(np.searchsorted(sends, times + 1e-9, side="right") - 1, 0, None)]


def planner_library(config: SamplingConfig, model: mujoco.MjModel) -> PlanLibrary:
    """The plan library `config` names, checked to fit its spline and `model`; LibraryError (one line)."""
    library = load_library(config.library or "")
    try:
        library.check_fits(model, config.num_knots, config.order, config.horizon * model.opt.timestep)
    except LibraryError as exc:
        raise LibraryError(f"{config.library}: {exc}") from None
    return library


def check_lookahead(value: object) -> float | str | None:
    """A real-time lookahead (how far `predict` looks ahead): None (off), "auto" (to the control
    period the plan will first act in) or seconds in [0, MAX_LOOKAHEAD_S]; ValueError in one line otherwise."""
    if value is None or value == "auto":
        return value
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not (math.isfinite(value) and 0.0 <= value <= MAX_LOOKAHEAD_S)
    ):
        raise ValueError(f"lookahead must be 'auto' or seconds in [0, {MAX_LOOKAHEAD_S:g}] (got {value!r})")
    return float(value)


def _rollout_costs(cost: CostFn, states: np.ndarray, sensordata: np.ndarray) -> np.ndarray:
    """Each rollout's cost (N,), +inf where it diverged (non-finite cost or exploding state)."""
    costs = np.asarray(cost(sensordata), dtype=float)
    # column 0 of a full-physics state is the time; max and min (NaN-propagating) read the states
    # without the temporaries of |state| < limit
    physics = states[..., 1:]
    inside = (physics.max(axis=(1, 2)) < DIVERGED_STATE) & (physics.min(axis=(1, 2)) > -DIVERGED_STATE)
    bad = ~np.isfinite(costs) | ~inside
    costs[bad] = np.inf
    return costs
