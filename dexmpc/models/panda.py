"""A Franka Emika Panda for the "ball flipping with a robot arm" scene, and the hand's mount on it.

Our arm is built from Franka's published kinematics (modified Denavit-Hartenberg: each link frame
is Rot_x(alpha) Trans_x(a) Rot_z(q) Trans_z(d) of the previous one), joint limits and link masses,
with capsules and cylinders for geometry (no meshes). A user's MuJoCo Menagerie checkout can stand
in for it (`menagerie_panda_spec`): its arm is loaded and its gripper stripped.

Joints 4 and 6 (horizontal at home, so they pitch and lift the hand) carry position actuators; the
other five stay joints, with their real limits, held at home by joint equality constraints. The arm
geoms are visual only (no contacts): the hand's own geoms are what the ball touches.
"""

from __future__ import annotations

import contextlib
import math
import re
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from dexmpc.models.official import ModelLoadError

JOINT_NAMES: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
ACTUATED_JOINTS: tuple[str, ...] = ("panda_joint4", "panda_joint6")
HELD_JOINTS: tuple[str, ...] = tuple(j for j in JOINT_NAMES if j not in ACTUATED_JOINTS)

# Franka's modified DH parameters for joints 1..7, then the flange offset along joint 7's axis.
DH_A = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
DH_D = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
DH_ALPHA = (0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2)
FLANGE_D = 0.107

JOINT_LIMITS: tuple[tuple[float, float], ...] = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
TORQUE_LIMITS = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # N m
LINK_MASSES = (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74)  # links 1..7, kg
BASE_MASS = 2.8  # link0, welded to the world: only for completeness

# Home: Franka's "ready" pose [0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4] with the shoulder and elbow
# opened (joints 2, 4) to put the hand about 0.55 m in front of the base and 0.65 m up, and the wrist
# (joint 6) bent so the flange points forward and `tilt` down. Joints 1, 3, 5 at zero keep the arm in
# the x-z plane, so the axes of joints 2, 4 and 6 are all horizontal (along world y). In that plane
# the flange pitch is q2 - q4 - q6 (+ a constant): q6 = q2 - q4 + pi/2 - tilt.
HOME_SHOULDER = -0.5  # q2
HOME_ELBOW = -2.3  # q4
HOME_ROLL = math.pi / 4  # q7: with MOUNT_MATRIX, the palm faces up


def home_qpos(tilt_deg: float = 20.0) -> np.ndarray:
    """The arm's home joint angles (panda_joint1..7) for a palm tilted fingertips-down by tilt_deg."""
    q6 = HOME_SHOULDER - HOME_ELBOW + math.pi / 2 - math.radians(tilt_deg)
    return np.array([0.0, HOME_SHOULDER, 0.0, HOME_ELBOW, 0.0, q6, HOME_ROLL])


# The hand's frame on link 7: the hand origin MOUNT_OFFSET past the flange along its axis (the wrist
# housing reaches 0.095 m behind the hand origin), fingers (+x) along the flange axis, rolled -45
# degrees about it (like Franka's own gripper), so that at q7 = pi/4 the palm normal (+z) points up.
MOUNT_OFFSET = 0.10
_S = math.sqrt(0.5)
MOUNT_MATRIX = np.column_stack([[0.0, 0.0, 1.0], [-_S, -_S, 0.0], [_S, -_S, 0.0]])  # columns: hand x, y, z

# Servo gains of the two actuated joints: kp (N m / rad), joint damping (N m s / rad), armature.
ARM_KP = {"panda_joint4": 800.0, "panda_joint6": 300.0}
ARM_DAMPING = {"panda_joint4": 65.0, "panda_joint6": 15.0}
ARM_ARMATURE = 0.1
# The held joints' equality constraints are soft (time constant clamped to 2 dt = 0.02 s at dt 0.01);
# a large reflected inertia on those joints keeps the reaction of fast joint 4/6 motion from moving
# them (about 5e-4 rad with joints 4 and 6 slammed across their command range). They never move, so
# it changes nothing else.
HELD_ARMATURE = 10.0
HELD_DAMPING = 50.0
# The servos' command range: home +- this (rad), within the joint limits. The planner's noise scales
# with the range; at +-0.5 rad the arm motion it causes costs so much under the paper's arm-flipping
# weights (PandaActuator 20) that no candidate ever beats the still nominal and nothing moves.
CTRL_BAND = 0.25

LINK_RADII = (0.06, 0.06, 0.06, 0.055, 0.055, 0.05, 0.045)
ARM_RGBA = (0.92, 0.92, 0.93, 1.0)
JOINT_RGBA = (0.25, 0.25, 0.28, 1.0)

FLANGE_SITE = "panda_mount"


@dataclass
class ArmSpec:
    """An uncompiled arm whose hand mount is the site `mount` (its frame is the hand frame)."""

    spec: mujoco.MjSpec
    mount: str


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _quat(mat: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(mat, dtype=float).flatten())
    return quat


def link_offsets() -> list[tuple[np.ndarray, np.ndarray]]:
    """(pos, rotation) of link i's frame in link i-1's at q = 0, for links 1..7 (modified DH:
    Rot_x(alpha) Trans_x(a) Rot_z(q) Trans_z(d) = Trans_x(a) Rot_x(alpha) Trans_z(d) Rot_z(q))."""
    out = []
    for a, d, alpha in zip(DH_A, DH_D, DH_ALPHA, strict=True):
        rot = _rot_x(alpha)
        out.append((np.array([a, 0.0, 0.0]) + rot @ np.array([0.0, 0.0, d]), rot))
    return out


def _mount_site(body: mujoco.MjsBody) -> None:
    body.add_site(
        name=FLANGE_SITE,
        pos=[0.0, 0.0, FLANGE_D + MOUNT_OFFSET],
        quat=_quat(MOUNT_MATRIX),
        size=[0.005, 0, 0],
        rgba=[1, 0, 0, 0],
    )


def _visual_geom(body: mujoco.MjsBody, name: str, kind: str, size: list[float], mass: float, **kwargs: object) -> None:
    """A geom that only looks and weighs: it touches nothing."""
    body.add_geom(
        name=name,
        type=getattr(mujoco.mjtGeom, f"mjGEOM_{kind.upper()}"),
        size=[*size, 0.0, 0.0][:3],
        mass=mass,
        contype=0,
        conaffinity=0,
        **kwargs,
    )


def panda_spec() -> ArmSpec:
    """Our primitive-geom Panda, base at the world origin, its hand mount site on link 7."""
    spec = mujoco.MjSpec()
    spec.modelname = "dexmpc_panda"
    spec.compiler.degree = False
    base = spec.worldbody.add_body(name="panda_link0")
    _visual_geom(base, "panda_link0", "cylinder", [0.09, 0.07], BASE_MASS, pos=[0, 0, 0.07], rgba=ARM_RGBA)
    parent = base
    offsets = link_offsets()
    for i, (pos, rot) in enumerate(offsets):
        name = JOINT_NAMES[i]
        body = parent.add_body(name=f"panda_link{i + 1}", pos=pos, quat=_quat(rot))
        body.gravcomp = 1.0  # Franka's controller compensates the arm's weight
        body.add_joint(
            name=name,
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            range=JOINT_LIMITS[i],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            armature=ARM_ARMATURE if name in ACTUATED_JOINTS else HELD_ARMATURE,
            damping=ARM_DAMPING.get(name, HELD_DAMPING),
        )
        radius, mass = LINK_RADII[i], LINK_MASSES[i]
        if i + 1 == len(offsets):  # link 7 also carries the flange and the hand adapter
            adapter = (MOUNT_OFFSET - 0.095) / 2
            _visual_geom(
                body, "panda_flange", "cylinder", [0.035, 0.006], 0.05, pos=[0, 0, FLANGE_D - 0.006], rgba=JOINT_RGBA
            )
            _visual_geom(
                body,
                "panda_adapter",
                "cylinder",
                [0.03, adapter],
                0.02,
                pos=[0, 0, FLANGE_D + adapter],
                rgba=JOINT_RGBA,
            )
            mass -= 0.07
        # the segment to the next joint (or the flange), and a housing around this joint's axis
        end = offsets[i + 1][0] if i + 1 < len(offsets) else np.array([0.0, 0.0, FLANGE_D])
        if i == 0:  # link 1 is the column from the base up to joint 2, below its own frame
            end = np.array([0.0, 0.0, -(DH_D[0] - 0.14)])
        housing = mass
        if np.linalg.norm(end) > 1e-6:
            _visual_geom(
                body, f"panda_link{i + 1}", "capsule", [radius], 0.7 * mass, fromto=[0, 0, 0, *end], rgba=ARM_RGBA
            )
            housing = 0.3 * mass
        _visual_geom(
            body, f"panda_joint{i + 1}_housing", "cylinder", [1.05 * radius, 1.1 * radius], housing, rgba=JOINT_RGBA
        )
        parent = body
    _mount_site(parent)
    return ArmSpec(spec, FLANGE_SITE)


def menagerie_panda_spec(path: str | Path) -> ArmSpec:
    """The arm of MuJoCo Menagerie's franka_emika_panda/panda.xml, gripper, actuators and
    keyframes stripped, joints renamed joint1..7 -> panda_joint1..7 (offline, checked only against a
    stand-in with Menagerie's layout: tests/test_panda.py)."""
    path = Path(path).expanduser().resolve()
    if not path.is_file():
        raise ModelLoadError(f"Menagerie Panda model not found: {path}")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as exc:
        raise ModelLoadError(f"cannot parse {path}: {str(exc).splitlines()[0]}") from exc
    spec.meshdir = str((path.parent / (spec.meshdir or "")).resolve())
    spec.texturedir = str((path.parent / (spec.texturedir or "")).resolve())
    names = {j.name for j in spec.joints}
    missing = [f"joint{i}" for i in range(1, 8) if f"joint{i}" not in names]
    if missing:
        raise ModelLoadError(f"{path} has no Panda joint(s) {', '.join(missing)}")
    for item in [*spec.actuators, *spec.keys, *spec.equalities, *spec.tendons, *spec.excludes]:
        spec.delete(item)
    link7 = spec.joint("joint7").parent
    for child in link7.bodies:  # the Franka gripper ("hand" with its fingers)
        spec.delete(child)
    for i in range(1, 8):
        joint = spec.joint(f"joint{i}")
        joint.name = f"panda_joint{i}"
        joint.range = JOINT_LIMITS[i - 1]
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.damping = [ARM_DAMPING.get(joint.name, HELD_DAMPING), 0.0, 0.0]  # linear damping only
        joint.armature = ARM_ARMATURE if joint.name in ACTUATED_JOINTS else HELD_ARMATURE
    for geom in spec.geoms:  # no arm contacts, as in our model
        geom.contype = 0
        geom.conaffinity = 0
    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0
        if re.fullmatch(r"link\d", body.name):
            body.name = f"panda_{body.name}"
    _mount_site(link7)
    return ArmSpec(spec, FLANGE_SITE)


def add_arm_control(spec: mujoco.MjSpec, home: np.ndarray) -> np.ndarray:
    """Hold the five passive joints at home (joint equalities) and add the position servos of
    joints 4 and 6 (call after the hand is attached, so they come after its actuators).

    Returns the servos' home commands.
    """
    for name in HELD_JOINTS:
        q = float(home[JOINT_NAMES.index(name)])
        spec.add_equality(
            name=f"hold_{name}",
            type=mujoco.mjtEq.mjEQ_JOINT,
            name1=name,
            data=[q] + [0.0] * 11,
            solref=[0.02, 1.0],
            solimp=[0.99, 0.999, 0.001, 0.5, 2.0],
        )
    commands = []
    for name in ACTUATED_JOINTS:
        i = JOINT_NAMES.index(name)
        q = float(home[i])
        low, high = JOINT_LIMITS[i]
        ctrl = [max(low, q - CTRL_BAND), min(high, q + CTRL_BAND)]
        kp = ARM_KP[name]
        spec.add_actuator(
            name=name,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            target=name,
            gaintype=mujoco.mjtGain.mjGAIN_FIXED,
            gainprm=[kp] + [0] * 9,
            biastype=mujoco.mjtBias.mjBIAS_AFFINE,
            biasprm=[0, -kp, 0] + [0] * 7,
            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
            ctrlrange=ctrl,
            forcelimited=mujoco.mjtLimited.mjLIMITED_TRUE,
            forcerange=[-TORQUE_LIMITS[i], TORQUE_LIMITS[i]],
        )
        commands.append(q)
    return np.array(commands)


@contextlib.contextmanager
def quiet_empty_prefix() -> Iterator[None]:
    """Silence only MuJoCo's "empty prefix" warning (from an attach with prefix ""), both the
    user-warning callback (which would also write MUJOCO_LOG.TXT) and the Python UserWarning."""
    previous = mujoco.get_mju_user_warning()

    def callback(message: str) -> None:
        if "empty prefix" in message:
            return
        if previous is not None:
            previous(message)
        else:
            warnings.warn(message, UserWarning, stacklevel=2)

    mujoco.set_mju_user_warning(callback)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*empty prefix.*", category=UserWarning)
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def attach_hand(arm: ArmSpec, hand: mujoco.MjSpec) -> None:
    """Attach the hand spec's bodies to the arm's mount site, names unchanged (empty prefix)."""
    with quiet_empty_prefix():
        arm.spec.attach(hand, prefix="", site=arm.spec.site(arm.mount))
