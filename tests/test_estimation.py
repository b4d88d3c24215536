"""Estimators (issue 17): the state rebuilt from sensors by name, and the paper's shadow."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dexmpc.estimation.full_state import FullStateEstimator
from dexmpc.estimation.injection import write_measured_state
from dexmpc.estimation.shadow import ShadowEstimator
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.plants.base import Observation
from dexmpc.plants.twin import PlantSpec, build_plant
from dexmpc.sensing.markers import MarkerNoise
from dexmpc.tasks.rolling import RollingTask

EXACT_MARKERS = MarkerNoise(noise_std_m=0.0, occluded_fraction=0.5, dropout_probability=0.0, outlier_fraction=0.0)


@pytest.fixture(scope="module")
def scene():
    return build_scene()


def _moving(scene, seed: int = 0) -> mujoco.MjData:
    """A data with the hand and ball in motion."""
    data = mujoco.MjData(scene.model)
    scene.reset(data, np.random.default_rng(seed))
    rng = np.random.default_rng(seed)
    data.ctrl[:] = rng.uniform(scene.ctrl_low, scene.ctrl_high)
    for _ in range(8):
        mujoco.mj_step(scene.model, data)
    return data


@pytest.mark.parametrize("arm", [False, True])
def test_the_state_rebuilt_from_the_sensors_is_the_state(arm):
    """The ball relative to the palm and the actuated joints come back exactly (on the arm the
    unactuated arm joints, which have no sensors, stay at home: they move by ~1e-4 rad)."""
    scene = build_scene(SceneOptions(arm=arm))
    data = _moving(scene)
    mujoco.mj_forward(scene.model, data)  # the sensors of the state now (a step leaves them a step behind)
    rebuilt = mujoco.MjData(scene.model)
    scene.reset(rebuilt)
    write_measured_state(scene, rebuilt, data.sensordata.copy(), data.time)
    for name in ("ball_pos", "ball_linvel", "ball_angvel", "hand_qpos", "hand_qvel"):
        got, expected = scene.sensor(rebuilt.sensordata, name), scene.sensor(data.sensordata, name)
        np.testing.assert_allclose(got, expected, atol=1e-6, err_msg=name)
    quat, expected = scene.sensor(rebuilt.sensordata, "ball_quat"), scene.sensor(data.sensordata, "ball_quat")
    assert abs(float(quat @ expected)) == pytest.approx(1.0, abs=1e-9)  # q and -q: the same orientation


def test_full_state_of_a_twin_is_rebuilt_in_the_planners_model(scene):
    task = RollingTask(scene)
    plant = build_plant(PlantSpec("perturbed", perturb={"friction": 0.8}), scene, task.initial_ctrl(), task)
    plant.reset(np.random.default_rng(0))
    plant.apply(task.initial_ctrl() + 0.1)
    plant.advance_to(0.1)
    obs = plant.observe()
    estimate = FullStateEstimator(scene).estimate(obs)
    np.testing.assert_allclose(estimate.sensordata, obs.sensordata, atol=1e-6)


def _shadowed(scene, *, joint_feedback: bool = False, markers: MarkerNoise = EXACT_MARKERS):
    task = RollingTask(scene)
    plant = build_plant(PlantSpec(markers=markers), scene, task.initial_ctrl(), task)
    shadow = ShadowEstimator(scene, task.initial_ctrl(), joint_feedback=joint_feedback)
    plant.reset(np.random.default_rng(0))
    shadow.reset(plant.time)
    return task, plant, shadow


def _nudge_ball(plant, offset) -> None:
    """Move the plant's ball by `offset` (world, m): something only the markers can tell."""
    plant.data.qpos[plant.scene.ball_qpos.start : plant.scene.ball_qpos.start + 3] += offset
    mujoco.mj_forward(plant.model, plant.data)


def test_the_shadow_takes_the_balls_position_from_the_markers(scene):
    _task, plant, shadow = _shadowed(scene)
    _nudge_ball(plant, [0.0, 0.01, 0.0])  # 1 cm aside: the shadow's own ball would stay put
    plant._restart_capture()
    estimate = shadow.estimate(plant.observe())
    got = scene.sensor(estimate.sensordata, "ball_world_pos")
    np.testing.assert_allclose(got, scene.sensor(plant.observe().sensordata, "ball_world_pos"), atol=1e-4)


def test_the_shadow_holds_the_balls_orientation_fixed(scene):
    task, plant, shadow = _shadowed(scene)
    plant.apply(task.initial_ctrl())
    plant.advance_to(0.3)
    estimate = shadow.estimate(plant.observe())
    np.testing.assert_allclose(scene.sensor(estimate.sensordata, "ball_angvel"), 0.0, atol=1e-9)
    quat = estimate.state[1 + scene.ball_qpos.start + 3 : 1 + scene.ball_qpos.stop]  # state: time, qpos, ...
    np.testing.assert_allclose(quat, [1.0, 0.0, 0.0, 0.0])


def test_without_joint_feedback_the_shadows_joints_are_its_own(scene):
    task, plant, shadow = _shadowed(scene)
    plant.data.qpos[plant.model.actuator_trnid[3, 0]] += 0.5  # the plant's index finger, unseen
    mujoco.mj_forward(plant.model, plant.data)
    estimate = shadow.estimate(plant.observe())
    assert scene.sensor(estimate.sensordata, "hand_qpos")[3] == pytest.approx(task.initial_ctrl()[3], abs=1e-6)


def test_joint_feedback_copies_the_plants_joint_angles(scene):
    _task, plant, shadow = _shadowed(scene, joint_feedback=True)
    plant.data.qpos[plant.model.actuator_trnid[3, 0]] += 0.5
    mujoco.mj_forward(plant.model, plant.data)
    obs = plant.observe()
    estimate = shadow.estimate(obs)
    expected = scene.sensor(obs.sensordata, "hand_qpos")
    np.testing.assert_allclose(scene.sensor(estimate.sensordata, "hand_qpos"), expected)


def test_the_shadow_is_stepped_with_the_commands_sent(scene):
    task, _plant, shadow = _shadowed(scene)
    command = task.initial_ctrl().copy()
    command[3] += 0.4
    shadow.apply(command)
    estimate = shadow.estimate(Observation(time=0.5))
    assert scene.sensor(estimate.sensordata, "hand_qpos")[3] > task.initial_ctrl()[3] + 0.2


def test_a_ball_put_back_leaves_the_shadows_hand_where_its_commands_took_it(scene):
    """After a drop only the ball starts over: the shadow's fingers stay with the plant's."""
    task, _plant, shadow = _shadowed(scene)
    command = task.initial_ctrl().copy()
    command[3] += 0.4
    shadow.apply(command)
    moved = scene.sensor(shadow.estimate(Observation(time=0.5)).sensordata, "hand_qpos")
    shadow.restart_ball(0.5)
    estimate = shadow.estimate(Observation(time=0.5))
    np.testing.assert_allclose(scene.sensor(estimate.sensordata, "hand_qpos"), moved)


def test_a_ball_put_back_rests_on_the_shadows_palm(scene):
    task, _plant, shadow = _shadowed(scene)
    shadow.apply(task.initial_ctrl())
    shadow.estimate(Observation(time=0.5))
    shadow.data.qpos[scene.ball_qpos.start + 1] += 0.05  # the shadow's ball rolled off toward the pinky
    shadow.restart_ball(0.5)
    estimate = shadow.estimate(Observation(time=0.5))
    np.testing.assert_allclose(scene.sensor(estimate.sensordata, "ball_world_pos"), scene.ball_rest_pos, atol=1e-9)


def test_the_plant_captures_markers_at_its_rate(scene):
    _task, plant, _ = _shadowed(scene)
    plant.observe()  # the frame taken at the reset
    plant.advance_to(0.1)
    assert len(plant.observe().markers) == 10  # 100 Hz


def test_marker_frames_arrive_after_the_latency(scene):
    _task, plant, _ = _shadowed(scene, markers=EXACT_MARKERS.model_copy(update={"latency_s": 0.05}))
    plant.advance_to(0.03)
    assert plant.observe().markers == ()
    plant.advance_to(0.06)
    frames = plant.observe().markers
    assert frames and all(f.arrival_time <= 0.06 + 1e-9 for f in frames)


def test_the_observation_age_counts_from_the_last_fitted_frame(scene):
    _task, plant, shadow = _shadowed(scene, markers=EXACT_MARKERS.model_copy(update={"latency_s": 0.02}))
    plant.advance_to(0.1)
    estimate = shadow.estimate(plant.observe())
    assert estimate.time - estimate.measured_at == pytest.approx(0.02, abs=1e-6)
