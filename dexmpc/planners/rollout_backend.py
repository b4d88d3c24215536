"""The one place that talks to mujoco.rollout: a persistent thread pool and its MjData."""

from __future__ import annotations

import os

import mujoco
import numpy as np
from mujoco import rollout

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def get_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
    mujoco.mj_getState(model, data, state, STATE_SPEC)
    return state


def set_state(model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray) -> None:
    mujoco.mj_setState(model, data, state, STATE_SPEC)


def rollout_threads(nthread: int | None = None) -> int:
    """The rollout threads a backend asked for `nthread` runs on (None: one per CPU)."""
    return max(1, nthread if nthread is not None else (os.cpu_count() or 1))


class RolloutBackend:
    """Rolls K open-loop control sequences out from one state on `nthread` threads."""

    def __init__(self, model: mujoco.MjModel, nthread: int | None = None) -> None:
        self.model = model
        self.nthread = rollout_threads(nthread)
        self.datas = [mujoco.MjData(model) for _ in range(self.nthread)]
        self._pool = rollout.Rollout(nthread=self.nthread if self.nthread > 1 else 0)
        self.nstate = mujoco.mj_stateSize(model, STATE_SPEC)
        self._buffers: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def run(
        self, initial_state: np.ndarray, controls: np.ndarray, models: list[mujoco.MjModel] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """controls (K, T, nu) from initial_state (nstate,) -> states (K, T, nstate), sensors (K, T, ns);
        `models`: one per rollout (copies of this model with other parameters; default: this one).

        Output buffers are reused between calls of the same shape; copy them to keep them.
        """
        k, t, _ = controls.shape
        if (k, t) not in self._buffers:
            self._buffers[(k, t)] = (
                np.empty((k, t, self.nstate)),
                np.empty((k, t, self.model.nsensordata)),
            )
        state, sensordata = self._buffers[(k, t)]
        x0 = np.broadcast_to(initial_state, (k, self.nstate))
        self._pool.rollout(
            self.model if models is None else models,
            self.datas,
            np.ascontiguousarray(x0),
            np.ascontiguousarray(controls),
            state=state,
            sensordata=sensordata,
        )
        return state, sensordata

    def run_variants(
        self, initial_state: np.ndarray, controls: np.ndarray, models: list[mujoco.MjModel], delays: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Each of K control sequences (K, T, nu) on each of R models (copies of this backend's
        model with other parameters) -> states (K, R, T, nstate), sensors (K, R, T, ns), one batch
        of K x R rollouts. A variant with a delay of d steps applies a sequence d steps late,
        holding candidate 0's first control (the command in flight) until then."""
        k, t, nu = controls.shape
        r = len(models)
        batch = np.empty((k, r, t, nu))
        batch[:] = controls[:, None]
        for i, d in enumerate(np.asarray(delays, dtype=int)):
            if d > 0:
                d = min(int(d), t)
                batch[:, i, d:] = controls[:, : t - d]
                batch[:, i, :d] = controls[0, 0]
        states, sensordata = self.run(initial_state, batch.reshape(k * r, t, nu), models * k)
        return states.reshape(k, r, t, -1), sensordata.reshape(k, r, t, -1)

    def close(self) -> None:
        self._pool.close()

    def __enter__(self) -> RolloutBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
