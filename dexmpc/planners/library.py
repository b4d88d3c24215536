"""A plan library: the plans a planner made at full budget, looked up by state to seed it at a small one.

A library holds, for many states a lock-step run planned from, the nominal knots its planner left
after all its iterations of that control period (the plan it sent). A planner given a library
(`library_candidates` = n > 0) replaces its last n candidates each iteration by the plans stored
for the n states nearest its own start state, so one real-time iteration can pick a plan that
took three iterations to find; the algorithm treats them as any other candidate.

Nearness is a weighted, standardised distance over qpos and qvel: each coordinate divided by its
spread over the library and multiplied by the weight the recording task gave it (a flip does not
care how the ball is turned, so flipping weighs the ball's orientation and spin 0). Knots are
stored relative to the plan's start (the planner's knot offsets are the same every iteration), so
a library fits any planner with the same knots, order, horizon span and actuators.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

FORMAT = "dexmpc-plan-library-1"
SPREAD_FLOOR = 1e-3  # a coordinate that never moved in the library counts as this spread


class LibraryError(ValueError):
    """A library that cannot be read, or does not fit the planner or model; one line."""


def state_key(model: mujoco.MjModel, state: np.ndarray) -> np.ndarray:
    """qpos and qvel of a full-physics state (rollout_backend.STATE_SPEC: time comes first)."""
    return np.asarray(state[1 : 1 + model.nq + model.nv])


@dataclass
class PlanLibrary:
    """keys (N, nq + nv), knots (N, S, nu), per-coordinate weights (nq + nv,), and what it was made with."""

    keys: np.ndarray
    knots: np.ndarray
    weights: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.keys = np.asarray(self.keys, dtype=np.float32)
        self.knots = np.asarray(self.knots, dtype=np.float32)
        self.weights = np.asarray(self.weights, dtype=np.float32)
        if self.keys.ndim != 2 or self.knots.ndim != 3 or len(self.keys) != len(self.knots) or not len(self.keys):
            raise LibraryError(
                f"a plan library needs N keys and N knot sets (got {self.keys.shape}, {self.knots.shape})"
            )
        if self.weights.shape != (self.keys.shape[1],):
            raise LibraryError(f"{self.weights.size} key weights for {self.keys.shape[1]} key coordinates")
        spread = np.maximum(self.keys.std(axis=0), SPREAD_FLOOR)
        self._scale = (self.weights / spread).astype(np.float32)
        self._points = self.keys * self._scale
        self._norms = np.einsum("ij,ij->i", self._points, self._points)

    def __len__(self) -> int:
        return len(self.keys)

    def nearest(self, key: np.ndarray, count: int) -> np.ndarray:
        """The knots (count, S, nu) stored for the `count` keys nearest `key`, nearest first."""
        count = min(count, len(self))
        query = np.asarray(key, dtype=np.float32) * self._scale
        # + |query|^2, the same for all. einsum, not @: a BLAS call's spinning threads would take the
        # cores from the rollout threads (a real-time iteration took 41 ms instead of 28 with @)
        distance = self._norms - 2.0 * np.einsum("ij,j->i", self._points, query)
        index = np.argpartition(distance, count - 1)[:count] if count < len(self) else np.arange(len(self))
        return self.knots[index[np.argsort(distance[index])]].astype(float)

    def check_fits(self, model: mujoco.MjModel, num_knots: int, order: int, span_s: float) -> None:
        """LibraryError (one line) unless plans from this library mean the same on this planner."""
        m = self.meta
        wanted = {"num_knots": num_knots, "order": order, "nu": model.nu, "nq": model.nq, "nv": model.nv}
        for name, value in wanted.items():
            if m.get(name) != value:
                raise LibraryError(f"the library was made with {name} = {m.get(name)}, this planner has {value}")
        if abs(float(m.get("span_s", -1.0)) - span_s) > 1e-9:
            raise LibraryError(
                f"the library's plans span {m.get('span_s')} s, this planner's {span_s:g} s (horizon x timestep)"
            )

    def save(self, path: str | Path) -> Path:
        """Write to `path` (.npz) atomically: a killed write leaves no half file. Keys and knots are
        stored as float16 (half the size; 1e-3 relative, well inside a plan's noise)."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez_compressed(
            tmp,
            keys=self.keys.astype(np.float16),
            knots=self.knots.astype(np.float16),
            weights=self.weights,
            meta=np.array(json.dumps({**self.meta, "format": FORMAT})),
        )
        os.replace(tmp, path)
        return path


def load_library(path: str | Path) -> PlanLibrary:
    """The library at `path`; LibraryError (one line) for a missing or unreadable file. A file read
    before and unchanged since is not read again (a run checks it, then its planner loads it)."""
    path = Path(path)
    if not path.is_file():
        raise LibraryError(f"no plan library at {path}")
    stat = path.stat()
    return _load(str(path.resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=4)
def _load(path: str, mtime_ns: int, size: int) -> PlanLibrary:
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("format") != FORMAT:
                raise LibraryError(f"not a plan library ({FORMAT})")
            return PlanLibrary(data["keys"], data["knots"], data["weights"], meta)
    except LibraryError as exc:
        raise LibraryError(f"{path}: {exc}") from None
    except (OSError, ValueError, KeyError) as exc:
        raise LibraryError(f"{path} is not a readable plan library ({type(exc).__name__})") from None
