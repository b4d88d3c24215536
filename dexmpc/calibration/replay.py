"""Replaying logged windows on a candidate model: how well it predicts the observed ball.

From each of many logged states (the joints from the log's joint measurements, or the command held
then when it has none; the ball at its observed position, its velocity by central differences of the
observed positions, orientation unknown so the identity, spin as if rolling on the palm when the ball
is near its resting height, else zero) the logged commands are replayed for `window` seconds, all
windows batched in one `mujoco.rollout` call (one model, many initial states). The error is the mean
distance (mm) of the predicted ball position to the observed one at the logged steps of the window.
Positions are in the hand frame from the reference point (`Scene.reference_rest_pos`), which no
candidate's palm parameters move, so every candidate is measured from the point the log was (and
"near its resting height" is near the reference's, for every candidate alike).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import rollout

from dexmpc.calibration.log import RunLog
from dexmpc.cost.weights import ConfigError
from dexmpc.models.scene import Scene
from dexmpc.planners.rollout_backend import STATE_SPEC, get_state

ROLLING_HEIGHT_M = 0.005  # a ball this close to its resting height is taken to roll on the palm


@dataclass(frozen=True)
class Windows:
    """The windows of one log: start rows, the rows they predict, the observed positions there."""

    log: RunLog
    starts: np.ndarray  # (M,) log rows the windows start from
    steps: int  # logged control steps per window

    @property
    def rows(self) -> np.ndarray:
        """(M, steps) the log rows each window predicts."""
        return self.starts[:, None] + np.arange(1, self.steps + 1)[None, :]

    @property
    def observed(self) -> np.ndarray:
        """(M, steps, 3) observed ball positions (hand frame, NaN where not observed)."""
        return self.log.ball_pos[self.rows]


def window_steps(window_s: float, log: RunLog) -> int:
    rate = float(log.header.get("control_hz", 30.0))
    return max(1, round(window_s * rate))


def log_windows(log: RunLog, window_s: float, stride: int = 1) -> Windows:
    """Every `stride`-th start row of `log` whose window fits in one segment, with an observed ball
    at the start and on both sides of it (the velocity's central difference)."""
    steps = window_steps(window_s, log)
    n = len(log.time)
    seen = np.isfinite(log.ball_pos).all(axis=1)
    starts = []
    for i in range(1, n - steps, stride):
        if log.segment[i - 1] != log.segment[i + steps]:
            continue
        if seen[i - 1] and seen[i] and seen[i + 1] and seen[i + 1 : i + steps + 1].any():
            starts.append(i)
    return Windows(log, np.array(starts, dtype=int), steps)


def check_replayable(scene: Scene) -> None:
    if scene.arm_qposadr.size:
        raise ConfigError("calibration replays logs of the fixed mount only (this log is from the arm)")


def _joint_basis(scene: Scene, addresses: np.ndarray, size: int) -> np.ndarray:
    """(size, nu): actuator-space joint values -> the qpos (or qvel) entries of every hand joint,
    coupled joints included (the tendon rule is linear)."""
    basis = np.zeros((size, scene.nu))
    for act in range(scene.nu):
        unit = np.zeros(scene.nu)
        unit[act] = 1.0
        column = np.zeros(size)
        scene.set_hand_joints(column, addresses, unit)
        basis[:, act] = column
    return basis


def initial_states(scene: Scene, windows: Windows) -> np.ndarray:
    """(M, nstate) the candidate model's states at the windows' starts (see the module's doc)."""
    check_replayable(scene)
    log, starts = windows.log, windows.starts
    model = scene.model
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    qpos_basis = _joint_basis(scene, model.jnt_qposadr, model.nq)
    qvel_basis = _joint_basis(scene, model.jnt_dofadr, model.nv)
    if log.has_joints:
        q, qd = log.hand_qpos[starts], log.hand_qvel[starts]
    else:  # position servos: the joints near the command they held, at rest
        q, qd = log.ctrl[np.maximum(starts - 1, 0)], np.zeros((len(starts), scene.nu))
    dt = (log.time[starts + 1] - log.time[starts - 1])[:, None]
    rel = log.ball_pos[starts]
    rel_vel = (log.ball_pos[starts + 1] - log.ball_pos[starts - 1]) / dt
    radius = scene.options.ball_radius
    spin = np.cross(np.array([0.0, 0.0, 1.0]), rel_vel) / radius
    spin[np.abs(rel[:, 2]) > ROLLING_HEIGHT_M] = 0.0  # the reference's height (a candidate's own fitted worse)
    rotation, reference = scene.hand_to_world, scene.reference_rest_pos
    base_qpos = data.qpos.copy()
    states = np.empty((len(starts), mujoco.mj_stateSize(model, STATE_SPEC)))
    ball_q, ball_v = scene.ball_qpos, scene.ball_qvel
    for j in range(len(starts)):
        data.qpos[:] = base_qpos + qpos_basis @ q[j]
        data.qvel[:] = qvel_basis @ qd[j]
        data.qpos[ball_q] = np.concatenate([reference + rotation @ rel[j], [1.0, 0.0, 0.0, 0.0]])
        data.qvel[ball_v] = np.concatenate([rotation @ rel_vel[j], rotation @ spin[j]])  # identity orientation
        data.time = log.time[starts[j]]
        states[j] = get_state(model, data)
    return states


def window_controls(scene: Scene, windows: Windows) -> tuple[np.ndarray, np.ndarray]:
    """The logged commands per physics step, (M, S, nu) (padded with the last), and (M, steps) the
    physics step after which each predicted row's time is reached."""
    log, starts, steps = windows.log, windows.starts, windows.steps
    timestep = scene.model.opt.timestep
    per_row = np.maximum(1, np.round(np.diff(log.time) / timestep).astype(int))  # physics steps a command held
    counts = per_row[starts[:, None] + np.arange(steps)[None, :]]  # (M, steps)
    ends = np.cumsum(counts, axis=1)
    total = int(ends[:, -1].max()) if len(starts) else 0
    controls = np.empty((len(starts), total, scene.nu))
    for j, i in enumerate(starts):
        sequence = np.repeat(log.ctrl[i : i + steps], counts[j], axis=0)
        controls[j, : len(sequence)] = sequence
        controls[j, len(sequence) :] = sequence[-1]
    return controls, ends - 1


def predict(scene: Scene, windows: Windows, nthread: int = 1) -> np.ndarray:
    """(M, steps, 3) the ball positions the candidate `scene` predicts at the windows' rows (hand frame)."""
    if not len(windows.starts):
        return np.zeros((0, windows.steps, 3))
    model = scene.model
    x0 = initial_states(scene, windows)
    controls, sample = window_controls(scene, windows)
    datas = [mujoco.MjData(model) for _ in range(max(1, nthread))]
    states, _ = rollout.rollout(model, datas, x0, controls)
    adr = 1 + scene.ball_qpos.start  # the state is [time, qpos, ...]
    ball = np.take_along_axis(states, sample[:, :, None], axis=1)[:, :, adr : adr + 3]
    return (ball - scene.reference_rest_pos) @ scene.hand_to_world  # world -> hand frame, per row


def errors_mm(predicted: np.ndarray, windows: Windows) -> np.ndarray:
    """Distances (mm) of predicted to observed positions, where observed (flat)."""
    distance = np.linalg.norm(predicted - windows.observed, axis=-1) * 1000.0
    return distance[np.isfinite(distance)]
