"""The hand on a Franka Panda: kinematics, limits, which joints move, the ball at home, the loop."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest

from dexmpc.cost.norms import NORMS
from dexmpc.cost.objective import Objective
from dexmpc.cost.weights import CostConfig, Weights
from dexmpc.models import panda
from dexmpc.models.official import ModelLoadError
from dexmpc.models.p0_params import ACTUATOR_NAMES
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.runtime.closed_loop import ClosedLoop
from dexmpc.tasks.base import HOLD_POSE
from dexmpc.tasks.rolling import RollingTask

# Franka's published numbers, written out here rather than imported from the model
PUBLISHED_LIMITS = [
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
]
DH = {  # modified DH: a, d, alpha for joints 1..7
    "a": [0, 0, 0, 0.0825, -0.0825, 0, 0.088],
    "d": [0.333, 0, 0.316, 0, 0.384, 0, 0],
    "alpha": [0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2],
}
PUBLISHED_MASSES = [4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74]
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
HELD = ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint5", "panda_joint7"]


@pytest.fixture(scope="module")
def arm():
    return build_scene(SceneOptions(arm=True))


def _qadr(model: mujoco.MjModel, name: str) -> int:
    return int(model.jnt_qposadr[model.joint(name).id])


def _at_home(scene) -> mujoco.MjData:
    """Reset, then the hand in the hold pose and the arm at home, as ClosedLoop.reset does."""
    data = mujoco.MjData(scene.model)
    scene.reset(data)
    scene.set_hand_pose(data, np.concatenate([HOLD_POSE, scene.arm_home]))
    mujoco.mj_forward(scene.model, data)
    return data


def _dh_flange(q: np.ndarray) -> np.ndarray:
    """World transform of the flange: prod_i Rot_x(alpha) Trans_x(a) Rot_z(q_i) Trans_z(d), then d = 0.107."""

    def rot_x(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rot_z(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def trans(x, z):
        out = np.eye(4)
        out[0, 3], out[2, 3] = x, z
        return out

    pose = np.eye(4)
    for i in range(7):
        pose = pose @ rot_x(DH["alpha"][i]) @ trans(DH["a"][i], 0) @ rot_z(q[i]) @ trans(0, DH["d"][i])
    return pose @ trans(0, 0.107)


# ---------------------------------------------------------------- the arm model


def test_joint_limits_are_the_published_ones(arm):
    m = arm.model
    for name, limits in zip(JOINTS, PUBLISHED_LIMITS, strict=True):
        j = m.joint(name)
        assert j.limited[0] == 1, name
        np.testing.assert_allclose(j.range, limits, err_msg=name)


def test_kinematics_follow_the_modified_dh_table(arm):
    m = arm.model
    data = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    link7 = m.body("panda_link7").id
    for q in [np.array([0, -math.pi / 4, 0, -3 * math.pi / 4, 0, math.pi / 2, math.pi / 4])] + [
        rng.uniform(*np.array(PUBLISHED_LIMITS).T) for _ in range(3)
    ]:
        data.qpos[[_qadr(m, n) for n in JOINTS]] = q
        mujoco.mj_kinematics(m, data)
        rot = data.xmat[link7].reshape(3, 3)
        flange = _dh_flange(q)
        np.testing.assert_allclose(data.xpos[link7] + rot @ [0, 0, 0.107], flange[:3, 3], atol=1e-9)
        np.testing.assert_allclose(rot, flange[:3, :3], atol=1e-9)
    # the ready pose puts the flange 0.307 m ahead of the base, 0.590 m up, pointing down
    np.testing.assert_allclose(
        _dh_flange(np.array([0, -math.pi / 4, 0, -3 * math.pi / 4, 0, math.pi / 2, 0]))[:3, 3],
        [0.3069, 0.0, 0.5903],
        atol=1e-4,
    )


def test_link_masses_are_the_published_ones(arm):
    masses = [arm.model.body(f"panda_link{i}").mass[0] for i in range(1, 8)]
    np.testing.assert_allclose(masses, PUBLISHED_MASSES, atol=1e-9)


def test_exactly_joints_4_and_6_are_actuated(arm):
    m = arm.model
    names = [m.actuator(i).name for i in range(m.nu)]
    assert names == [*ACTUATOR_NAMES, "panda_joint4", "panda_joint6"]
    targets = [m.joint(m.actuator_trnid[i, 0]).name for i in range(11, 13)]
    assert targets == ["panda_joint4", "panda_joint6"]
    driven = {m.joint(m.actuator_trnid[i, 0]).name for i in range(m.nu)}
    assert not driven & set(HELD)
    # command ranges inside the joint limits, around home; the home commands are the home angles
    for act, joint in ((11, "panda_joint4"), (12, "panda_joint6")):
        low, high = m.actuator_ctrlrange[act]
        jlow, jhigh = m.joint(joint).range
        assert jlow <= low < arm.arm_home[act - 11] < high <= jhigh
    np.testing.assert_allclose(arm.arm_home, arm.arm_home_qpos[[3, 5]])
    # the held joints have one joint equality each, at their home angle
    assert m.neq == len(HELD)
    held = {m.joint(m.eq_obj1id[e]).name: m.eq_data[e, 0] for e in range(m.neq)}
    assert set(held) == set(HELD)
    for name, value in held.items():
        assert value == pytest.approx(arm.arm_home_qpos[JOINTS.index(name)])
    assert np.all(m.eq_obj2id == -1)


def test_held_joints_stay_home_under_random_commands(arm):
    m = arm.model
    data = _at_home(arm)
    rng = np.random.default_rng(0)
    held = [_qadr(m, n) for n in HELD]
    home = arm.arm_home_qpos[[JOINTS.index(n) for n in HELD]]
    worst = 0.0
    for k in range(200):  # 2 s, a new random arm command every 0.1 s
        if k % 10 == 0:
            data.ctrl[11:] = rng.uniform(arm.ctrl_low[11:], arm.ctrl_high[11:])
        mujoco.mj_step(m, data)
        worst = max(worst, float(np.max(np.abs(data.qpos[held] - home))))
    assert worst < 1e-3  # measured 5.0e-4
    assert np.all(np.isfinite(data.qpos))


def test_arm_follows_a_step_on_joint_4(arm):
    m = arm.model
    data = _at_home(arm)
    j4, j6 = _qadr(m, "panda_joint4"), _qadr(m, "panda_joint6")
    start = data.qpos[j4]
    step = arm.ctrl_high[11] - arm.arm_home[0]  # to the top of its command range
    assert step > 0.2
    data.ctrl[11] = arm.ctrl_high[11]
    for _ in range(20):
        mujoco.mj_step(m, data)
    moved = data.qpos[j4] - start
    assert 0.5 * step < moved < 1.02 * step  # measured 0.81 of the step after 0.2 s
    for _ in range(30):
        mujoco.mj_step(m, data)
    assert data.qpos[j4] - start == pytest.approx(step, abs=0.01)  # settled, no overshoot to speak of
    assert abs(data.qpos[j6] - arm.arm_home[1]) < 0.01
    # the arm sensors read the joint
    mujoco.mj_forward(m, data)
    assert arm.sensor(data.sensordata, "arm_qpos")[0] == pytest.approx(data.qpos[j4])


# ---------------------------------------------------------------- the scene


def test_hand_frame_and_rest_point_come_from_forward_kinematics(arm):
    m = arm.model
    data = mujoco.MjData(m)
    arm.reset(data)
    np.testing.assert_allclose(data.qpos[arm.arm_qposadr], arm.arm_home_qpos)
    site = m.site("ball_target").id
    np.testing.assert_allclose(data.site_xpos[site], arm.ball_rest_pos, atol=1e-12)
    np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3), arm.hand_to_world, atol=1e-12)
    # palm up, fingertips forward (+x) and 20 degrees down, like the fixed mount
    t = math.radians(20.0)
    np.testing.assert_allclose(
        arm.hand_to_world, [[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]], atol=1e-9
    )
    np.testing.assert_allclose(data.xpos[m.body("hand").id], arm.hand_origin, atol=1e-12)
    assert arm.floor_z == 0.0 and m.geom("floor").pos[2] == 0.0
    assert arm.hand_origin[2] > 0.4  # well above the floor
    # joints 4 and 6 are horizontal at home: they pitch the hand
    for name in ("panda_joint4", "panda_joint6"):
        assert abs(data.xaxis[m.joint(name).id][2]) < 1e-9
    # the ball starts at rest on the palm's optimal point
    np.testing.assert_allclose(arm.sensor(data.sensordata, "ball_pos"), 0.0, atol=1e-9)
    assert m.camera("side") is not None and m.key("home") is not None


def test_sensor_blocks(arm):
    s = arm.sensors
    assert s["arm_qpos"].stop - s["arm_qpos"].start == 2
    assert s["arm_qvel"].stop - s["arm_qvel"].start == 2
    assert s["hand_qpos"].stop - s["hand_qpos"].start == 11
    assert s["hand_qvel"].stop - s["hand_qvel"].start == 11
    data = _at_home(arm)
    np.testing.assert_allclose(arm.sensor(data.sensordata, "arm_qpos"), arm.arm_home)
    np.testing.assert_allclose(arm.sensor(data.sensordata, "hand_qpos"), HOLD_POSE)


def test_gravity_in_the_hand_frame_follows_the_arms_tilt(arm):
    data = _at_home(arm)
    data.qpos[_qadr(arm.model, "panda_joint6")] += 0.3  # pitches the hand by 0.3 rad
    mujoco.mj_forward(arm.model, data)
    hand_to_world = data.site_xmat[arm.model.site("ball_target").id].reshape(3, 3)
    measured = arm.gravity_in_hand(data.sensordata)
    np.testing.assert_allclose(measured, hand_to_world.T @ arm.model.opt.gravity, atol=1e-12)
    assert np.linalg.norm(measured - arm.gravity_hand) > 1.0  # not the home pose's


def test_fixed_mount_has_no_arm():
    fixed = build_scene(SceneOptions())
    assert fixed.floor_z == pytest.approx(-0.25)
    assert fixed.arm_home.size == 0 and fixed.arm_qposadr.size == 0
    assert "arm_qvel" not in fixed.sensors and fixed.model.nu == 11


def test_ball_rests_in_the_palm_at_home(arm):
    m = arm.model
    data = _at_home(arm)
    task = RollingTask(arm)
    data.ctrl[:] = task.initial_ctrl()
    for _ in range(200):  # 2 s
        mujoco.mj_step(m, data)
    assert np.linalg.norm(arm.sensor(data.sensordata, "ball_pos")) < 0.04  # measured 2.6 cm
    assert not task.is_dropped(data.sensordata)


def test_a_dropped_ball_goes_back_onto_the_palm_where_it_is_now(arm):
    m = arm.model
    data = _at_home(arm)
    data.ctrl[11:] = arm.ctrl_low[11:]  # move the hand away from home
    for _ in range(100):
        mujoco.mj_step(m, data)
    arm.place_ball(data, np.random.default_rng(0))
    mujoco.mj_forward(m, data)
    assert np.linalg.norm(arm.sensor(data.sensordata, "ball_pos")) < 0.005  # within the 3 mm jitter
    assert np.linalg.norm(data.qpos[arm.ball_qpos][:3] - arm.ball_rest_pos) > 0.05


def test_attach_writes_no_log_and_no_warning(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    before = mujoco.get_mju_user_warning()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        build_scene(SceneOptions(arm=True))
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert mujoco.get_mju_user_warning() is before


# ---------------------------------------------------------------- the loop


def test_closed_loop_on_the_arm_and_the_panda_term(arm):
    weights = Weights(in_hand=(1000, 1000, 1000), hold_ball=10, faive_actuator=0.1, panda_actuator=20)
    task = RollingTask(arm, CostConfig(weights=weights))
    loop = ClosedLoop(task, task.planner_defaults.model_copy(update={"iterations": 1}), seed=0, nthread=1)
    try:
        result = loop.run_lockstep(1.0)
    finally:
        loop.close()
    assert result.planner_iterations == 30 and len(result.log.times) == 30
    assert np.all(np.isfinite(result.log.array()))
    assert all(np.isfinite(v) for v in result.log.term_costs[-1].values())
    # the planner's noise moves the arm; the term costs w ||qd_arm||^2 of the arm sensors
    rows = result.log.array()
    assert np.abs(arm.sensor(rows, "arm_qvel")).max() > 0
    row = rows[-1].copy()
    row[arm.sensors["arm_qvel"]] = [0.5, -0.3]
    cost = task.objective.term_costs(row[None])["panda_actuator"][0]
    expected = 20 * NORMS["quadratic"](np.array([0.5, -0.3]), 0.0)
    assert cost == pytest.approx(float(expected)) and cost > 0
    zero = Objective(arm, CostConfig(weights=Weights(panda_actuator=0)), task.targets)
    assert zero.term_costs(row[None])["panda_actuator"][0] == 0.0


# ---------------------------------------------------------------- other models


def test_official_hand_on_the_arm(official_model_path: Path):
    scene = build_scene(SceneOptions(arm=True, hand="official", model_path=str(official_model_path)))
    m = scene.model
    assert [m.actuator(i).name for i in range(m.nu)] == [*ACTUATOR_NAMES, "panda_joint4", "panda_joint6"]
    data = _at_home(scene)
    data.ctrl[:] = RollingTask(scene).initial_ctrl()
    for _ in range(100):
        mujoco.mj_step(m, data)
    assert np.linalg.norm(scene.sensor(data.sensordata, "ball_pos")) < 0.06  # measured 5.0 cm, as fixed


def test_missing_menagerie_file_raises(tmp_path):
    missing = tmp_path / "mujoco_menagerie" / "franka_emika_panda" / "panda.xml"
    with pytest.raises(ModelLoadError, match=r"panda\.xml"):
        build_scene(SceneOptions(arm=True, arm_model_path=str(missing)))


def _menagerie_like_xml() -> str:
    """A stand-in laid out like Menagerie's panda.xml (classes, link0..7, joint1..7, a gripper on a
    tendon and an equality, actuator1..8, a keyframe), with primitives instead of its meshes."""
    links = [
        ("link1", "0 0 0.333", "1 0 0 0", ""),
        ("link2", "0 0 0", "1 -1 0 0", ' range="-1.7628 1.7628"'),
        ("link3", "0 -0.316 0", "1 1 0 0", ""),
        ("link4", "0.0825 0 0", "1 1 0 0", ' range="-3.0718 -0.0698"'),
        ("link5", "-0.0825 0.384 0", "1 -1 0 0", ""),
        ("link6", "0 0 0", "1 1 0 0", ' range="-0.0175 3.7525"'),
        ("link7", "0.088 0 0", "1 1 0 0", ""),
    ]
    body = (
        '<body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">'
        '<geom type="box" size="0.02 0.1 0.03" mass="0.73"/>'
        '<body name="left_finger" pos="0 0 0.0584"><joint name="finger_joint1" class="finger"/>'
        '<geom type="box" size="0.01 0.01 0.02" mass="0.015"/></body>'
        '<body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1"><joint name="finger_joint2" class="finger"/>'
        '<geom type="box" size="0.01 0.01 0.02" mass="0.015"/></body></body>'
    )
    for i, (name, pos, quat, extra) in reversed(list(enumerate(links, start=1))):
        body = (
            f'<body name="{name}" pos="{pos}" quat="{quat}"><joint name="joint{i}"{extra}/>'
            f'<geom type="capsule" size="0.05" fromto="0 0 0 0 0 0.05" mass="1"/>{body}</body>'
        )
    actuators = "".join(
        f'<general class="panda" name="actuator{i}" joint="joint{i}" gainprm="4500" biasprm="0 -4500 -450"/>'
        for i in range(1, 8)
    )
    return f"""<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <option integrator="implicitfast"/>
  <default>
    <default class="panda">
      <joint armature="0.1" damping="1" axis="0 0 1" range="-2.8973 2.8973"/>
      <general dyntype="none" biastype="affine" ctrlrange="-2.8973 2.8973" forcerange="-87 87"/>
      <default class="finger"><joint axis="0 1 0" type="slide" range="0 0.04"/></default>
    </default>
  </default>
  <worldbody>
    <light name="top" pos="0 0 2" mode="trackcom"/>
    <body name="link0" childclass="panda"><geom type="cylinder" size="0.06 0.05" mass="2"/>{body}</body>
  </worldbody>
  <tendon><fixed name="split"><joint joint="finger_joint1" coef="0.5"/><joint joint="finger_joint2" coef="0.5"/>
  </fixed></tendon>
  <equality><joint joint1="finger_joint1" joint2="finger_joint2" solimp="0.95 0.99 0.001" solref="0.005 1"/>
  </equality>
  <actuator>{actuators}
    <general class="panda" name="actuator8" tendon="split" forcerange="-100 100" ctrlrange="0 255"
             gainprm="0.01568627451 0 0" biasprm="0 -100 -10"/>
  </actuator>
  <keyframe><key name="home" qpos="0 0 0 -1.57079 0 1.57079 -0.7853 0.04 0.04"
                 ctrl="0 0 0 -1.57079 0 1.57079 -0.7853 255"/></keyframe>
</mujoco>"""


def test_a_menagerie_layout_loads_without_its_gripper(tmp_path, arm):
    path = tmp_path / "franka_emika_panda" / "panda.xml"
    path.parent.mkdir()
    path.write_text(_menagerie_like_xml())
    scene = build_scene(SceneOptions(arm=True, arm_model_path=str(path)))
    m = scene.model
    assert [m.actuator(i).name for i in range(m.nu)] == [*ACTUATOR_NAMES, "panda_joint4", "panda_joint6"]
    names = {m.joint(i).name for i in range(m.njnt)}
    assert set(JOINTS) <= names and not names & {"finger_joint1", "finger_joint2", *(f"joint{i}" for i in range(8))}
    assert m.ntendon == arm.model.ntendon and m.neq == len(HELD) and m.nkey == 1
    # same kinematics as ours: the same hand frame and resting point
    np.testing.assert_allclose(scene.hand_to_world, arm.hand_to_world, atol=1e-9)
    np.testing.assert_allclose(scene.ball_rest_pos, arm.ball_rest_pos, atol=1e-9)
    data = _at_home(scene)
    for _ in range(50):
        mujoco.mj_step(m, data)
    assert np.linalg.norm(scene.sensor(data.sensordata, "ball_pos")) < 0.04


def test_home_pose_follows_the_tilt():
    for tilt in (10.0, 30.0):
        q = panda.home_qpos(tilt)
        scene = build_scene(SceneOptions(arm=True, tilt_deg=tilt))
        np.testing.assert_allclose(scene.arm_home_qpos, q)
        x = scene.hand_to_world[:, 0]  # fingertips forward, tilt down
        assert math.degrees(math.asin(-x[2])) == pytest.approx(tilt, abs=1e-6)
        assert scene.hand_to_world[2, 2] == pytest.approx(math.cos(math.radians(tilt)))  # palm up
