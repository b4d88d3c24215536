"""The ball scene around either hand model: mount tilt, floor, ball, sensors, camera.

Every quantity the costs read is a sensor, expressed in the hand frame (see p0_params): the planner
gets (K, T, nsensor) arrays straight from `mujoco.rollout` and the costs slice them by name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np

from dexmpc.models import panda
from dexmpc.models.hand_spec import HandSpec
from dexmpc.models.official import ModelLoadError, official_hand_spec
from dexmpc.models.p0_hand import hand_spec
from dexmpc.models.p0_params import ACTUATOR_NAMES, HandParams

HandModel = Literal["ours", "official"]

BALL_RADIUS = 0.0325  # 6.5 cm diameter
BALL_MASS = 0.050
FLOOR_DEPTH = 0.25  # floor this far below the hand's origin (fixed mount)
ARM_FLOOR_Z = 0.0  # the arm stands on the floor
CAMERA_OFFSET = np.array([0.08, -0.42, 0.22])  # the "side" camera, from the hand's origin
# on the arm, further back: the hand moves with joints 4 and 6, the flips go higher, the wrist shows
ARM_CAMERA_OFFSET = np.array([0.0, -0.75, 0.25])
ARM_CAMERA_XYAXES = [1, 0, 0, 0, 0.3, 0.95]
LIGHT_OFFSET = np.array([0.1, -0.3, 0.6])
ARM_QPOS_SENSORS = tuple(f"q_{name}" for name in panda.ACTUATED_JOINTS)
ARM_QVEL_SENSORS = tuple(f"qd_{name}" for name in panda.ACTUATED_JOINTS)
WORLD_UP_SENSOR = "world_up"  # on the arm: the world's +z in the moving hand frame


@dataclass(frozen=True)
class SceneOptions:
    hand: HandModel = "ours"
    model_path: str | None = None  # the official MJCF, when hand == "official"
    tilt_deg: float = 20.0  # palm up, fingertips tilted down by this angle
    timestep: float = 0.01
    ball_radius: float = BALL_RADIUS
    ball_mass: float = BALL_MASS
    hand_params: HandParams | None = None  # our model's dimensions (None: the P0 defaults)
    # The hand on a Franka Panda (joints 4 and 6 actuated) instead of the fixed mount; tilt_deg
    # then sets the arm's home pose.
    arm: bool = False
    arm_model_path: str | None = None  # with arm: Menagerie's franka_emika_panda/panda.xml (None: ours)


@dataclass
class Scene:
    """A compiled scene and where to find things in it."""

    model: mujoco.MjModel
    options: SceneOptions
    sensors: dict[str, slice] = field(default_factory=dict)
    ball_qpos: slice = field(default_factory=lambda: slice(0))
    ball_qvel: slice = field(default_factory=lambda: slice(0))
    ball_rest_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))  # world frame
    hand_to_world: np.ndarray = field(default_factory=lambda: np.eye(3))  # rotation, hand -> world
    # hand frame: the ball's target (ball_target, ball_rest_pos) from the point logs measure it from;
    # zero unless a calibration moved the palm (models/hand_spec.py `reference`)
    target_from_reference: np.ndarray = field(default_factory=lambda: np.zeros(3))
    arm_home: np.ndarray = field(default_factory=lambda: np.zeros(0))  # arm actuator commands at rest
    hand_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    floor_z: float = -FLOOR_DEPTH  # world height of the floor's surface
    # the arm's joints (panda_joint1..7; empty without an arm): qpos addresses and home angles
    arm_qposadr: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    arm_home_qpos: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def nu(self) -> int:
        return self.model.nu

    @property
    def ctrl_low(self) -> np.ndarray:
        return self.model.actuator_ctrlrange[:, 0].copy()

    @property
    def ctrl_high(self) -> np.ndarray:
        return self.model.actuator_ctrlrange[:, 1].copy()

    def reset(self, data: mujoco.MjData, rng: np.random.Generator | None = None) -> None:
        """Hand at rest (all joints at 0, thumb opposed a little), an arm at home, ball resting in
        the palm."""
        mujoco.mj_resetData(self.model, data)
        data.qpos[self.arm_qposadr] = self.arm_home_qpos
        self.place_ball(data, rng)
        mujoco.mj_forward(self.model, data)

    def set_hand_pose(self, data: mujoco.MjData, pose: np.ndarray) -> None:
        """Put the hand at an actuator-space pose with every tendon constraint satisfied (and
        command that pose)."""
        self.set_hand_joints(data.qpos, self.model.jnt_qposadr, pose)
        data.ctrl[:] = pose

    def set_hand_joints(self, values: np.ndarray, addresses: np.ndarray, per_actuator: np.ndarray) -> None:
        """Write actuator-space joint values into `values` (qpos with jnt_qposadr, or qvel with
        jnt_dofadr): each actuated joint, then the joints the two-joint fixed tendons couple to it
        (c1 q1 + c2 q2 = 0: the rolling-joint twins and the DIP couplings), walked until every
        coupled joint follows. The relation is linear, so velocities follow the same way."""
        m = self.model
        known: set[int] = set()
        for act, value in enumerate(per_actuator):
            joint = int(m.actuator_trnid[act, 0])
            values[addresses[joint]] = value
            known.add(joint)
        changed = True
        while changed:
            changed = False
            for (j1, c1), (j2, c2) in self._joint_couplings():
                for (src, cs), (dst, cd) in (((j1, c1), (j2, c2)), ((j2, c2), (j1, c1))):
                    if src in known and dst not in known:
                        values[addresses[dst]] = -cs / cd * values[addresses[src]]
                        known.add(dst)
                        changed = True

    def _joint_couplings(self) -> list[tuple[tuple[int, float], tuple[int, float]]]:
        m = self.model
        pairs = []
        for t in range(m.ntendon):
            adr, num = m.tendon_adr[t], m.tendon_num[t]
            if num == 2 and all(m.wrap_type[adr + i] == mujoco.mjtWrap.mjWRAP_JOINT for i in range(2)):
                pairs.append(
                    ((int(m.wrap_objid[adr]), m.wrap_prm[adr]), (int(m.wrap_objid[adr + 1]), m.wrap_prm[adr + 1]))
                )
        return pairs

    def place_ball(self, data: mujoco.MjData, rng: np.random.Generator | None = None) -> None:
        """Put the ball at rest on the palm's optimal point (with a small random offset if rng).

        On the arm that is where the palm is now (the arm may have moved it from home)."""
        pos, hand_to_world = self.ball_rest_pos.copy(), self.hand_to_world
        if self.arm_qposadr.size:
            mujoco.mj_kinematics(self.model, data)
            site = self.model.site("ball_target").id
            pos, hand_to_world = data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()
        quat = np.array([1.0, 0.0, 0.0, 0.0])
        if rng is not None:
            pos += hand_to_world @ np.array([*rng.uniform(-0.003, 0.003, 2), 0.0])
            quat = rng.normal(size=4)
            quat /= np.linalg.norm(quat)
        data.qpos[self.ball_qpos] = np.concatenate([pos, quat])
        data.qvel[self.ball_qvel] = 0.0

    @property
    def reference_rest_pos(self) -> np.ndarray:
        """World position of the point logs measure the ball from (the hand at home)."""
        return self.ball_rest_pos - self.hand_to_world @ self.target_from_reference

    @property
    def gravity_hand(self) -> np.ndarray:
        """Gravity in the hand frame (m/s^2) at the mount's pose (the arm's home pose on the arm)."""
        return self.hand_to_world.T @ self.model.opt.gravity

    def gravity_in_hand(self, sensordata: np.ndarray) -> np.ndarray:
        """Gravity in the hand frame at each state of (..., nsensordata): (..., 3) on the arm, whose
        joints tilt the hand; the mount's constant (3,) on a fixed mount."""
        if WORLD_UP_SENSOR not in self.sensors:
            return self.gravity_hand
        # every scene built here keeps MuJoCo's gravity along world z
        return self.model.opt.gravity[2] * self.sensor(sensordata, WORLD_UP_SENSOR)

    def sensor(self, sensordata: np.ndarray, name: str) -> np.ndarray:
        """A named sensor's values from (..., nsensordata) arrays."""
        return sensordata[..., self.sensors[name]]


def _tilt_quat(tilt_deg: float) -> np.ndarray:
    # rotation about +y by +tilt takes +x (fingertips) downward
    half = math.radians(tilt_deg) / 2
    return np.array([math.cos(half), 0.0, math.sin(half), 0.0])


def _hand(options: SceneOptions) -> HandSpec:
    if options.hand == "ours":
        hand = hand_spec(options.hand_params, options.ball_radius)
    elif options.hand == "official":
        if not options.model_path:
            raise ModelLoadError("--model official needs --model-path PATH to faive_hand.xml")
        hand = official_hand_spec(options.model_path, options.ball_radius)
    else:
        raise ModelLoadError(f"unknown hand model {options.hand!r} (choose 'ours' or 'official')")
    return hand


def build_scene(options: SceneOptions | None = None) -> Scene:
    """Compile the ball scene for the chosen hand model, on the fixed mount or on the arm."""
    options = options or SceneOptions()
    hand = _hand(options)
    if options.arm:
        return _build_arm_scene(options, hand)

    spec = hand.spec
    spec.modelname = f"dexmpc_ball_scene_{options.hand}"
    _configure(spec, options)

    world = spec.worldbody
    world.add_light(pos=LIGHT_OFFSET, dir=[0, 0.4, -1], diffuse=[0.8, 0.8, 0.8])
    _add_floor(spec, [0.1, 0.0, -FLOOR_DEPTH])

    tilt = _tilt_quat(options.tilt_deg)
    root_quat = np.zeros(4)
    mujoco.mju_mat2Quat(root_quat, hand.root_to_hand.flatten())
    mounted = np.zeros(4)
    mujoco.mju_mulQuat(mounted, tilt, root_quat)
    spec.body(hand.root).quat = mounted
    target_local, to_target = _add_ball_target(hand, options)

    hand_to_world = np.zeros(9)
    mujoco.mju_quat2Mat(hand_to_world, tilt)
    hand_to_world = hand_to_world.reshape(3, 3)
    rest = hand_to_world @ target_local

    _add_ball(spec, options, rest)
    world.add_camera(name="side", pos=CAMERA_OFFSET, xyaxes=[1, 0, 0, 0, 0.45, 0.89])

    _add_sensors(spec)
    model = _compile(spec)

    scene = Scene(model, options, ball_rest_pos=rest, hand_to_world=hand_to_world, target_from_reference=to_target)
    _locate(scene)
    return scene


def _build_arm_scene(options: SceneOptions, hand: HandSpec) -> Scene:
    """The hand on the Panda's flange; the ball's rest point and the hand frame come from forward
    kinematics at the arm's home pose."""
    arm = panda.menagerie_panda_spec(options.arm_model_path) if options.arm_model_path else panda.panda_spec()
    home = panda.home_qpos(options.tilt_deg)
    spec = arm.spec
    spec.modelname = f"dexmpc_ball_scene_{options.hand}_panda"
    _configure(spec, options)

    world = spec.worldbody
    light = world.add_light(pos=LIGHT_OFFSET, dir=[0, 0.4, -1], diffuse=[0.8, 0.8, 0.8])
    _add_floor(spec, [0.3, 0.0, ARM_FLOOR_Z])

    root = hand.spec.body(hand.root)
    root.quat = _mat_quat(hand.root_to_hand)  # the mount site's frame is the hand frame
    root.gravcomp = 1.0  # the arm's controller carries the hand's weight (not the fingers')
    _, target_from_reference = _add_ball_target(hand, options)
    panda.attach_hand(arm, hand.spec)

    ball = _add_ball(spec, options, np.zeros(3))
    camera = world.add_camera(name="side", pos=ARM_CAMERA_OFFSET, xyaxes=ARM_CAMERA_XYAXES)
    _add_sensors(spec)
    _add_arm_sensors(spec)
    arm_home = panda.add_arm_control(spec, home)

    # forward kinematics at home: where the hand frame and the ball's resting point are
    model = _compile(spec, attached=True)
    data = mujoco.MjData(model)
    qposadr = np.array([model.jnt_qposadr[model.joint(name).id] for name in panda.JOINT_NAMES])
    data.qpos[qposadr] = home
    mujoco.mj_kinematics(model, data)
    target = model.site("ball_target").id
    rest = data.site_xpos[target].copy()
    hand_to_world = data.site_xmat[target].reshape(3, 3).copy()
    origin = data.xpos[model.body(hand.root).id].copy()

    ball.pos = rest
    camera.pos = origin + ARM_CAMERA_OFFSET
    light.pos = origin + LIGHT_OFFSET
    key_qpos = data.qpos.copy()  # for viewers: the arm at home, the ball on the palm
    ball_adr = model.jnt_qposadr[model.joint("ball").id]
    key_qpos[ball_adr : ball_adr + 7] = [*rest, 1.0, 0.0, 0.0, 0.0]
    spec.add_key(name="home", qpos=key_qpos, ctrl=np.concatenate([np.zeros(model.nu - len(arm_home)), arm_home]))
    model = _compile(spec, attached=True)

    scene = Scene(
        model=model,
        options=options,
        ball_rest_pos=rest,
        hand_to_world=hand_to_world,
        target_from_reference=target_from_reference,
        arm_home=arm_home,
        hand_origin=origin,
        floor_z=ARM_FLOOR_Z,
        arm_qposadr=qposadr,
        arm_home_qpos=home,
    )
    _locate(scene)
    return scene


def _mat_quat(mat: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(mat, dtype=float).flatten())
    return quat


def _configure(spec: mujoco.MjSpec, options: SceneOptions) -> None:
    spec.compiler.degree = False
    spec.option.timestep = options.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.visual.quality.shadowsize = 1024
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960


def _add_floor(spec: mujoco.MjSpec, pos: list[float]) -> None:
    grid = spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.25, 0.3, 0.35],
        rgb2=[0.3, 0.35, 0.4],
        width=256,
        height=256,
    )
    spec.add_material(name="floor", texrepeat=[8, 8], textures=["", grid.name])
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[1.0, 1.0, 0.05],
        pos=pos,
        material="floor",
        contype=2,
        conaffinity=2,
    )


def _add_ball_target(hand: HandSpec, options: SceneOptions) -> tuple[np.ndarray, np.ndarray]:
    """The ball's optimal point on the palm, a site in the hand frame; returns its hand-frame position
    and its offset from the reference point (HandSpec.reference)."""
    target_local = hand.palm_center + np.array([0.0, 0.0, options.ball_radius + 0.001])
    hand.add_hand_site("ball_target", target_local, size=[0.003, 0, 0], rgba=[0, 1, 0, 0.5])
    reference = hand.palm_center if hand.reference is None else hand.reference
    return target_local, hand.palm_center - reference


def _add_ball(spec: mujoco.MjSpec, options: SceneOptions, pos: np.ndarray) -> mujoco.MjsBody:
    ball_tex = spec.add_texture(
        name="ball",
        type=mujoco.mjtTexture.mjTEXTURE_CUBE,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.9, 0.35, 0.1],
        rgb2=[0.15, 0.15, 0.6],
        width=64,
        height=64,
    )
    spec.add_material(name="ball", textures=["", ball_tex.name])
    ball = spec.worldbody.add_body(name="ball", pos=pos)
    ball.add_freejoint(name="ball")
    ball.add_geom(
        name="ball",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[options.ball_radius, 0, 0],
        mass=options.ball_mass,
        material="ball",
        friction=[1.0, 0.005, 0.001],
        condim=3,
        contype=3,
        conaffinity=3,
    )
    return ball


def _compile(spec: mujoco.MjSpec, attached: bool = False) -> mujoco.MjModel:
    try:
        if attached:  # the hand was attached with an empty prefix (see panda.attach_hand)
            with panda.quiet_empty_prefix():
                return spec.compile()
        return spec.compile()
    except Exception as exc:
        raise ModelLoadError(f"scene does not compile: {str(exc).splitlines()[0]}") from exc


def _locate(scene: Scene) -> None:
    model = scene.model
    scene.sensors = _sensor_slices(model)
    jnt = model.joint("ball")
    scene.ball_qpos = slice(jnt.qposadr[0], jnt.qposadr[0] + 7)
    scene.ball_qvel = slice(jnt.dofadr[0], jnt.dofadr[0] + 6)


def _add_sensors(spec: mujoco.MjSpec) -> None:
    site = mujoco.mjtObj.mjOBJ_SITE
    body = mujoco.mjtObj.mjOBJ_XBODY
    S = mujoco.mjtSensor
    rel = dict(objtype=body, objname="ball", reftype=site, refname="ball_target")
    spec.add_sensor(name="ball_pos", type=S.mjSENS_FRAMEPOS, **rel)
    spec.add_sensor(name="ball_quat", type=S.mjSENS_FRAMEQUAT, **rel)
    spec.add_sensor(name="ball_linvel", type=S.mjSENS_FRAMELINVEL, **rel)
    spec.add_sensor(name="ball_angvel", type=S.mjSENS_FRAMEANGVEL, **rel)
    spec.add_sensor(name="ball_world_pos", type=S.mjSENS_FRAMEPOS, objtype=body, objname="ball")
    for name in ACTUATOR_NAMES:
        spec.add_sensor(name=f"q_{name}", type=S.mjSENS_ACTUATORPOS, objtype=mujoco.mjtObj.mjOBJ_ACTUATOR, objname=name)
    for name in ACTUATOR_NAMES:
        spec.add_sensor(
            name=f"qd_{name}", type=S.mjSENS_ACTUATORVEL, objtype=mujoco.mjtObj.mjOBJ_ACTUATOR, objname=name
        )


def _add_arm_sensors(spec: mujoco.MjSpec) -> None:
    """Positions, then velocities, of the arm's actuated joints (after the hand's sensors), then the
    world's up axis in the hand frame."""
    joint = mujoco.mjtObj.mjOBJ_JOINT
    for kind, names in (
        (mujoco.mjtSensor.mjSENS_JOINTPOS, ARM_QPOS_SENSORS),
        (mujoco.mjtSensor.mjSENS_JOINTVEL, ARM_QVEL_SENSORS),
    ):
        for name, sensor in zip(panda.ACTUATED_JOINTS, names, strict=True):
            spec.add_sensor(name=sensor, type=kind, objtype=joint, objname=name)
    # the arm tilts the hand (joints 4 and 6 pitch it by up to +-0.5 rad): gravity in the hand frame
    # changes along a rollout, so it is measured at each step (the world body's z axis)
    spec.add_sensor(
        name=WORLD_UP_SENSOR,
        type=mujoco.mjtSensor.mjSENS_FRAMEZAXIS,
        objtype=mujoco.mjtObj.mjOBJ_XBODY,
        objname="world",
        reftype=mujoco.mjtObj.mjOBJ_SITE,
        refname="ball_target",
    )


def _sensor_slices(model: mujoco.MjModel) -> dict[str, slice]:
    out: dict[str, slice] = {}
    for i in range(model.nsensor):
        s = model.sensor(i)
        out[s.name] = slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))
    # the hand's joint positions and velocities as contiguous blocks
    first, last = out[f"q_{ACTUATOR_NAMES[0]}"], out[f"q_{ACTUATOR_NAMES[-1]}"]
    out["hand_qpos"] = slice(first.start, last.stop)
    first, last = out[f"qd_{ACTUATOR_NAMES[0]}"], out[f"qd_{ACTUATOR_NAMES[-1]}"]
    out["hand_qvel"] = slice(first.start, last.stop)
    if ARM_QPOS_SENSORS[0] in out:  # the arm's actuated joints, likewise
        out["arm_qpos"] = slice(out[ARM_QPOS_SENSORS[0]].start, out[ARM_QPOS_SENSORS[-1]].stop)
        out["arm_qvel"] = slice(out[ARM_QVEL_SENSORS[0]].start, out[ARM_QVEL_SENSORS[-1]].stop)
    return out


def model_path_exists(path: str | Path) -> bool:
    return Path(path).expanduser().is_file()
