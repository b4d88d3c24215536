"""Residuals r_i(x) of the eight terms (and Landing, ours), vectorised over any leading (K, T) axes.

Everything is read from sensors expressed in the hand frame (dexmpc.models.scene), so a residual
is a slice plus, for some terms, a target the task sets each control step.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from dexmpc.models.scene import Scene


@dataclass
class Targets:
    """What the task currently asks for; the task updates these, the costs read them."""

    ball_quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    height: float = 0.0  # ball height above its resting point in the palm (hand z, m)
    # where In Hand pulls the ball: offset from its resting point in the palm (hand frame, m)
    in_hand_point: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hold_pose: np.ndarray = field(default_factory=lambda: np.zeros(11))
    flat_pose: np.ndarray = field(default_factory=lambda: np.zeros(11))


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) arrays (w, x, y, z)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


# conj(t) * q as quat_multiply writes it, for one target t: component c of the product is
# sum_i SIGNS[c, i] * conj(t)_i * q[PRODUCT_INDEX[c, i]], summed in i's order
PRODUCT_INDEX = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
SIGNS = np.array([[1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, -1.0], [1.0, -1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0]])


def quat_difference(q: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) taking `target` to `q`, in [0, pi] (like mju_subQuat).

    For one target quaternion (the hot loop's orientation residual) the product conj(target) * q
    is one gather, one multiply and one sum: the products and sums of quat_multiply in its order
    (the same bits) in 3 array operations instead of 28."""
    target = np.asarray(target, dtype=float)
    if target.shape == (4,):
        err = (q[..., PRODUCT_INDEX] * (SIGNS * quat_conjugate(target))).sum(axis=-1)
    else:
        err = quat_multiply(quat_conjugate(target), q)
    err = np.where(err[..., :1] < 0, -err, err)  # shortest way round
    vec = err[..., 1:]
    sin_half = np.sqrt(np.sum(vec * vec, axis=-1, keepdims=True))
    angle = 2.0 * np.arctan2(sin_half, err[..., :1])
    scale = np.where(sin_half > 1e-12, angle / np.maximum(sin_half, 1e-12), 2.0)
    return vec * scale


def axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def landing_point(ball_pos: np.ndarray, ball_vel: np.ndarray, gravity: np.ndarray) -> np.ndarray:
    """Where a ball in free flight comes back down to its resting height (hand z = 0): (..., 2), the
    hand-frame x, y at the later root of z + v_z t + g_z t^2 / 2 = 0. A ball at rest lands where it
    is; one below the plane, or that cannot reach it, lands where it would be at the apex (t >= 0).
    `gravity` in the hand frame: (3,), or (..., 3) per state where the hand tilts (on the arm)."""
    gz = gravity[..., 2]
    z, vz = ball_pos[..., 2], ball_vel[..., 2]
    t = np.maximum((vz + np.sqrt(np.maximum(vz * vz - 2.0 * gz * z, 0.0))) / -gz, 0.0)[..., None]
    return ball_pos[..., :2] + ball_vel[..., :2] * t + 0.5 * gravity[..., :2] * t * t


def _arm_qvel(scene: Scene, sensordata: np.ndarray) -> np.ndarray:
    if "arm_qvel" in scene.sensors:
        return scene.sensor(sensordata, "arm_qvel")
    return np.zeros((*sensordata.shape[:-1], 0))


def _landing(scene: Scene, sensordata: np.ndarray, targets: Targets) -> np.ndarray:
    # a flip thrown too far lands off the palm after the horizon ends: cost it where it is thrown
    ball_pos, ball_vel = scene.sensor(sensordata, "ball_pos"), scene.sensor(sensordata, "ball_linvel")
    return landing_point(ball_pos, ball_vel, scene.gravity_in_hand(sensordata)) - targets.in_hand_point[:2]


Residual = Callable[[Scene, np.ndarray, Targets], np.ndarray]

RESIDUALS: dict[str, Residual] = {
    "in_hand": lambda scene, data, targets: scene.sensor(data, "ball_pos") - targets.in_hand_point,
    "orientation": lambda scene, data, targets: quat_difference(scene.sensor(data, "ball_quat"), targets.ball_quat),
    "linear_velocity": lambda scene, data, targets: scene.sensor(data, "ball_linvel"),
    "height": lambda scene, data, targets: scene.sensor(data, "ball_pos")[..., 2:3] - targets.height,
    "flat_hand": lambda scene, data, targets: scene.sensor(data, "hand_qpos") - targets.flat_pose,
    "hold_ball": lambda scene, data, targets: scene.sensor(data, "hand_qpos") - targets.hold_pose,
    "faive_actuator": lambda scene, data, targets: scene.sensor(data, "hand_qvel"),
    "panda_actuator": lambda scene, data, targets: _arm_qvel(scene, data),
    "landing": _landing,
}


def residuals(
    scene: Scene, sensordata: np.ndarray, targets: Targets, names: Iterable[str] | None = None
) -> dict[str, np.ndarray]:
    """The residuals of `names` (default: every term), each (..., d), from (..., nsensordata); the
    objective asks only for the terms it weighs, so an unused term costs nothing in the hot loop."""
    return {name: RESIDUALS[name](scene, sensordata, targets) for name in (RESIDUALS if names is None else names)}
