"""The objective J = sum_t sum_i w_i n_i(r_i(x_t)) over a rollout, with per-term breakdowns.

J sums (does not average) the running cost over the horizon's T steps, as Eq. (3) of the paper;
so J scales with T and weights tuned at one T carry over only roughly to another.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dexmpc.cost.norms import NORMS, signed_quadratic
from dexmpc.cost.residuals import Targets, residuals
from dexmpc.cost.weights import TERM_NAMES, CostConfig, NormChoice
from dexmpc.models.scene import Scene

DEFAULT_NORMS: dict[str, NormChoice] = {
    "in_hand": NormChoice(name="quadratic"),
    "orientation": NormChoice(name="quadratic"),
    "linear_velocity": NormChoice(name="quadratic"),
    "height": NormChoice(name="abs"),
    "flat_hand": NormChoice(name="quadratic"),
    "hold_ball": NormChoice(name="quadratic"),
    "faive_actuator": NormChoice(name="quadratic"),
    "panda_actuator": NormChoice(name="quadratic"),
    "landing": NormChoice(name="quadratic"),
}


@dataclass(frozen=True)
class _Axes:
    """A per-axis weight vector as the objective applies it: the axes with a weight, their
    weights, and which of them are rewards (negative: signed quadratic; None if none is)."""

    columns: np.ndarray
    weights: np.ndarray
    rewarded: np.ndarray | None


def _axes(weight: np.ndarray) -> _Axes:
    columns = np.flatnonzero(weight != 0.0)
    rewarded = weight[columns] < 0.0
    return _Axes(columns, weight[columns], rewarded if rewarded.any() else None)


class Objective:
    """Evaluates the cost of sensor trajectories for one weight set and the task's targets."""

    def __init__(self, scene: Scene, cost: CostConfig, targets: Targets) -> None:
        self.scene = scene
        self.targets = targets
        self._evaluated: tuple[object, float] = (None, 0.0)  # the set last evaluated, since when
        self.set_cost(cost)

    def set_cost(self, cost: CostConfig) -> None:
        """Use `cost` from the next evaluation on. The weights and norms are swapped as one object,
        so an evaluation running in another thread (the real-time planner's) finishes with the set
        it started with: each planner iteration sees one consistent set."""
        norms = {name: cost.norms.get(name, DEFAULT_NORMS[name]) for name in TERM_NAMES}
        w = cost.weights
        weights = {name: np.atleast_1d(np.asarray(getattr(w, name), dtype=float)) for name in TERM_NAMES}
        weighed = w.weighed_terms()  # the residuals to compute
        per_axis = {name: _axes(weight) for name, weight in weights.items() if weight.size > 1}
        self._terms: tuple[
            CostConfig, dict[str, NormChoice], dict[str, np.ndarray], tuple[str, ...], dict[str, _Axes]
        ] = (cost, norms, weights, weighed, per_axis)

    @property
    def cost(self) -> CostConfig:
        return self._terms[0]

    def in_use_since(self, cost: CostConfig) -> float | None:
        """perf_counter() when `cost` (a set given to set_cost) was first used to cost candidates
        (a call, not a term breakdown); None if the set used last is another."""
        terms, since = self._evaluated
        return since if terms is not None and terms[0] is cost else None

    @property
    def norms(self) -> dict[str, NormChoice]:
        return self._terms[1]

    def term_costs(self, sensordata: np.ndarray) -> dict[str, np.ndarray]:
        """Per-term running cost, each shaped like sensordata without its last axis."""
        return self._term_costs(sensordata, self._terms)  # one read: a concurrent set_cost applies from the next call

    def _term_costs(self, sensordata: np.ndarray, terms: tuple, every_term: bool = True) -> dict[str, np.ndarray]:
        """Per-term costs in TERM_NAMES order; `every_term=False` leaves out the terms that cost
        nothing (unweighed, or no residual on this scene) instead of giving them zeros."""
        _cost, norms, weights, weighed, per_axis = terms
        res = residuals(self.scene, sensordata, self.targets, weighed)
        shape = sensordata.shape[:-1]
        out: dict[str, np.ndarray] = {}
        for name in TERM_NAMES:
            weight = weights[name]
            r = res.get(name)
            if r is None or r.shape[-1] == 0:
                if every_term:
                    out[name] = np.zeros(shape)
                continue
            choice = norms[name]
            norm = NORMS[choice.name]
            if weight.size == 1:
                out[name] = weight[0] * norm(r, choice.param)
                continue
            # per-axis weights: sum_j w_j n(r_j) over the weighed axes j in order; negative
            # velocity weights reward +v_j. The norm of each component alone, all at once.
            axes = per_axis[name]  # a weighed term: at least one axis has a weight
            components = r[..., axes.columns, None]
            each = norm(components, choice.param)
            if axes.rewarded is not None:
                each = np.where(axes.rewarded, signed_quadratic(components), each)
            out[name] = (axes.weights * each).sum(axis=-1)
        return out

    def __call__(self, sensordata: np.ndarray) -> np.ndarray:
        """Total return J per trajectory: sensordata (K, T, ns) -> (K,)."""
        terms = self._terms
        if terms is not self._evaluated[0]:  # a planner's first evaluation with a new set (its latency)
            self._evaluated = (terms, time.perf_counter())
        # the zeros of the unused terms would add nothing (x + 0.0 is x): the same sum, bit for bit
        running = sum(self._term_costs(sensordata, terms, every_term=False).values())
        if isinstance(running, int):  # nothing weighed
            return np.zeros(sensordata.shape[:-2])
        return running.sum(axis=-1)
