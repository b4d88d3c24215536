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

from dexmpc.models.official import ModelLoadError, official_hand_spec
from dexmpc.models.p0_hand import hand_spec
from dexmpc.models.p0_params import ACTUATOR_NAMES, HandParams

HandModel = Literal["ours", "official"]

BALL_RADIUS = 0.0325  # 6.5 cm diameter
BALL_MASS = 0.050
FLOOR_DEPTH = 0.25  # floor this far below the hand's origin


@dataclass(frozen=True)
class SceneOptions:
    hand: HandModel = "ours"
    model_path: str | None = None  # the official MJCF, when hand == "official"
    tilt_deg: float = 20.0  # palm up, fingertips tilted down by this angle
    timestep: float = 0.01
    ball_radius: float = BALL_RADIUS
    ball_mass: float = BALL_MASS
    hand_params: HandParams | None = None  # our model's dimensions (None: the P0 defaults)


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
    arm_home: np.ndarray = field(default_factory=lambda: np.zeros(0))  # arm actuator commands at rest
    hand_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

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
        """Hand at rest (all joints at 0, thumb opposed a little), ball resting in the palm."""
        mujoco.mj_resetData(self.model, data)
        self.place_ball(data, rng)
        mujoco.mj_forward(self.model, data)

    def set_hand_pose(self, data: mujoco.MjData, pose: np.ndarray) -> None:
        """Put the hand at an actuator-space pose with every tendon constraint satisfied.

        Sets each actuated joint, then walks the two-joint fixed tendons (c1 q1 + c2 q2 = 0: the
        rolling-joint twins and the DIP couplings) until every coupled joint follows.
        """
        m = self.model
        known: set[int] = set()
        for act, value in enumerate(pose):
            joint = int(m.actuator_trnid[act, 0])
            data.qpos[m.jnt_qposadr[joint]] = value
            known.add(joint)
        pairs = []
        for t in range(m.ntendon):
            adr, num = m.tendon_adr[t], m.tendon_num[t]
            if num == 2 and all(m.wrap_type[adr + i] == mujoco.mjtWrap.mjWRAP_JOINT for i in range(2)):
                pairs.append(
                    ((int(m.wrap_objid[adr]), m.wrap_prm[adr]), (int(m.wrap_objid[adr + 1]), m.wrap_prm[adr + 1]))
                )
        changed = True
        while changed:
            changed = False
            for (j1, c1), (j2, c2) in pairs:
                for (src, cs), (dst, cd) in (((j1, c1), (j2, c2)), ((j2, c2), (j1, c1))):
                    if src in known and dst not in known:
                        data.qpos[m.jnt_qposadr[dst]] = -cs / cd * data.qpos[m.jnt_qposadr[src]]
                        known.add(dst)
                        changed = True
        data.ctrl[:] = pose

    def place_ball(self, data: mujoco.MjData, rng: np.random.Generator | None = None) -> None:
        """Put the ball at rest on the palm's optimal point (with a small random offset if rng)."""
        pos = self.ball_rest_pos.copy()
        quat = np.array([1.0, 0.0, 0.0, 0.0])
        if rng is not None:
            pos += self.hand_to_world @ np.array([*rng.uniform(-0.003, 0.003, 2), 0.0])
            quat = rng.normal(size=4)
            quat /= np.linalg.norm(quat)
        data.qpos[self.ball_qpos] = np.concatenate([pos, quat])
        data.qvel[self.ball_qvel] = 0.0

    def sensor(self, sensordata: np.ndarray, name: str) -> np.ndarray:
        """A named sensor's values from (..., nsensordata) arrays."""
        return sensordata[..., self.sensors[name]]


def _tilt_quat(tilt_deg: float) -> np.ndarray:
    # rotation about +y by +tilt takes +x (fingertips) downward
    half = math.radians(tilt_deg) / 2
    return np.array([math.cos(half), 0.0, math.sin(half), 0.0])


def build_scene(options: SceneOptions | None = None) -> Scene:
    """Compile the ball scene for the chosen hand model."""
    options = options or SceneOptions()
    if options.hand == "ours":
        hand = hand_spec(options.hand_params)
    elif options.hand == "official":
        if not options.model_path:
            raise ModelLoadError("--model official needs --model-path PATH to faive_hand.xml")
        hand = official_hand_spec(options.model_path)
    else:
        raise ModelLoadError(f"unknown hand model {options.hand!r} (choose 'ours' or 'official')")

    spec = hand.spec
    spec.modelname = f"dexmpc_ball_scene_{options.hand}"
    spec.compiler.degree = False
    spec.option.timestep = options.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.visual.quality.shadowsize = 1024
    spec.visual.quality.offsamples = 0
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960

    world = spec.worldbody
    world.add_light(pos=[0.1, -0.3, 0.6], dir=[0, 0.4, -1], diffuse=[0.8, 0.8, 0.8])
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
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[1.0, 1.0, 0.05],
        pos=[0.1, 0.0, -FLOOR_DEPTH],
        material="floor",
        contype=2,
        conaffinity=2,
    )

    tilt = _tilt_quat(options.tilt_deg)
    root_quat = np.zeros(4)
    mujoco.mju_mat2Quat(root_quat, hand.root_to_hand.flatten())
    mounted = np.zeros(4)
    mujoco.mju_mulQuat(mounted, tilt, root_quat)
    spec.body(hand.root).quat = mounted
    target_local = hand.palm_center + np.array([0.0, 0.0, options.ball_radius + 0.001])
    hand.add_hand_site("ball_target", target_local, size=[0.003, 0, 0], rgba=[0, 1, 0, 0.5])

    hand_to_world = np.zeros(9)
    mujoco.mju_quat2Mat(hand_to_world, tilt)
    hand_to_world = hand_to_world.reshape(3, 3)
    rest = hand_to_world @ target_local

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
    ball = world.add_body(name="ball", pos=rest)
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

    world.add_camera(
        name="side",
        pos=[0.08, -0.42, 0.22],
        xyaxes=[1, 0, 0, 0, 0.45, 0.89],
    )

    _add_sensors(spec)
    try:
        model = spec.compile()
    except Exception as exc:
        raise ModelLoadError(f"scene does not compile: {str(exc).splitlines()[0]}") from exc

    scene = Scene(model=model, options=options, ball_rest_pos=rest, hand_to_world=hand_to_world)
    scene.sensors = _sensor_slices(model)
    jnt = model.joint("ball")
    scene.ball_qpos = slice(jnt.qposadr[0], jnt.qposadr[0] + 7)
    scene.ball_qvel = slice(jnt.dofadr[0], jnt.dofadr[0] + 6)
    return scene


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
    return out


def model_path_exists(path: str | Path) -> bool:
    return Path(path).expanduser().is_file()
