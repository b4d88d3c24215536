"""Plants: the closed loop talks to a Plant only; SimPlant keeps the Plant contract."""

from __future__ import annotations

import ast
import inspect

import mujoco
import numpy as np
import pytest

from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.planners.rollout_backend import get_state
from dexmpc.plants import SimPlant
from dexmpc.runtime import closed_loop
from dexmpc.tasks.base import HOLD_POSE
from dexmpc.tasks.catching import CatchingTask
from dexmpc.tasks.rolling import RollingTask

CONTROL_PERIOD = 1.0 / 30.0


@pytest.fixture(scope="module")
def scene():
    return build_scene(SceneOptions())


@pytest.fixture
def plant(scene):
    task = RollingTask(scene)
    plant = SimPlant(scene, task.initial_ctrl(), scenario=task)
    plant.reset(np.random.default_rng(0))
    return plant


def test_the_closed_loop_never_touches_mujoco_itself():
    """No mj_* call and no MjData in closed_loop.py: stepping and writing the state is the plant's."""
    tree = ast.parse(inspect.getsource(closed_loop))
    names = {node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute)}
    assert {n for n in names if n.startswith("mj_") or n == "MjData"} == set()


def test_reset_starts_at_time_zero_in_the_initial_pose(scene, plant):
    obs = plant.observe()
    assert obs.time == 0.0
    np.testing.assert_allclose(scene.sensor(obs.sensordata, "hand_qpos"), HOLD_POSE)


def test_advance_to_reaches_the_control_time(plant):
    plant.apply(HOLD_POSE)
    restarted = plant.advance_to(CONTROL_PERIOD)
    assert not restarted
    assert plant.time == pytest.approx(CONTROL_PERIOD, abs=plant.model.opt.timestep)
    assert plant.time >= CONTROL_PERIOD - 1e-9


def test_reached_is_where_advance_to_stops(plant):
    plant.advance_to(CONTROL_PERIOD)  # 0.04 s on the 10-ms grid
    expected = [plant.reached(k * CONTROL_PERIOD) for k in (2, 3, 4)]
    landed = []
    for k in (2, 3, 4):
        plant.advance_to(k * CONTROL_PERIOD)
        landed.append(plant.time)
    off_grid = [k * CONTROL_PERIOD for k in (2, 3, 4)]
    assert expected == pytest.approx(landed, abs=1e-12) and landed != pytest.approx(off_grid)


def test_apply_sets_the_commands_the_plant_runs_with(plant):
    ctrl = np.clip(HOLD_POSE + 0.1, plant.scene.ctrl_low, plant.scene.ctrl_high)
    plant.apply(ctrl)
    np.testing.assert_array_equal(plant.data.ctrl, ctrl)


def test_an_observation_is_the_time_stamped_true_state(plant):
    plant.apply(HOLD_POSE)
    plant.advance_to(2 * CONTROL_PERIOD)
    obs = plant.observe()
    assert obs.time == plant.data.time
    np.testing.assert_array_equal(obs.state, get_state(plant.model, plant.data))
    np.testing.assert_array_equal(obs.sensordata, plant.data.sensordata)


def test_an_observation_is_a_snapshot(plant):
    obs = plant.observe()
    before = obs.state.copy(), obs.sensordata.copy()
    plant.apply(HOLD_POSE + 0.2)
    plant.advance_to(CONTROL_PERIOD)
    np.testing.assert_array_equal(obs.state, before[0])
    np.testing.assert_array_equal(obs.sensordata, before[1])


def test_a_diverged_plant_restarts_at_rest_at_the_target_time(plant, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its warning to ./MUJOCO_LOG.TXT
    plant.data.qvel[0] = np.nan
    assert plant.advance_to(CONTROL_PERIOD) is True
    assert plant.divergences == 1
    assert plant.time == pytest.approx(CONTROL_PERIOD)
    np.testing.assert_array_equal(plant.data.qvel, 0.0)


def test_the_scenario_runs_on_the_plant_reset(scene):
    """Catching's scenario throws the ball at reset: it starts in flight, not at rest in the palm."""
    task = CatchingTask(scene, throws=1)
    plant = SimPlant(scene, task.initial_ctrl(), scenario=task)
    plant.reset(np.random.default_rng(0))
    assert np.linalg.norm(plant.data.qvel[scene.ball_qvel][:3]) > 0.5


def test_replace_ball_puts_it_back_in_the_palm_at_rest(scene, plant):
    plant.data.qpos[scene.ball_qpos.start : scene.ball_qpos.start + 3] = scene.ball_rest_pos - [0.0, 0.0, 0.2]
    plant.data.qvel[scene.ball_qvel] = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0]
    mujoco.mj_forward(plant.model, plant.data)
    plant.replace_ball()
    assert np.linalg.norm(scene.sensor(plant.observe().sensordata, "ball_pos")) < 0.005
    np.testing.assert_array_equal(plant.data.qvel[scene.ball_qvel], 0.0)


def test_the_real_time_loop_runs_the_plant_through_every_control_period(scene):
    task = RollingTask(scene)
    tiny = task.planner_defaults.model_copy(update={"num_samples": 4, "horizon": 5})
    loop = closed_loop.ClosedLoop(task, tiny, nthread=1)
    try:
        episode = loop.run_realtime(0.5)
    finally:
        loop.close()
    assert len(episode.log.times) == 15
    assert loop.plant.time == pytest.approx(0.5)
