"""The lock-step closed loop on the rolling task: drops, determinism, drop handling."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.planners.registry import planner_config
from dexmpc.runtime.closed_loop import ClosedLoop, first_send_after
from dexmpc.tasks.base import HOLD_POSE, TaskError
from dexmpc.tasks.rolling import RollingTask, parse_axis


@pytest.fixture(scope="module")
def scene():
    return build_scene(SceneOptions())


def _run(scene, seed: int = 0, duration: float = 3.0, nthread: int | None = None, **planner):
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults.model_copy(update=planner), seed=seed, nthread=nthread)
    try:
        return loop.run_lockstep(duration)
    finally:
        loop.close()


@pytest.fixture(scope="module")
def seed0(scene):
    return _run(scene, seed=0)


def test_metrics_of_a_three_second_run(seed0):
    m = seed0.metrics
    assert {"rotational_velocity_rad_s", "drops_per_minute"} <= set(m)
    assert m["duration_s"] == 3.0
    assert np.isfinite(m["rotational_velocity_rad_s"])
    # drops per minute = drops / (3 s / 60 s) = 20 * drops
    assert m["drops_per_minute"] == pytest.approx(20.0 * m["drops"])
    assert m["drops"] == len(seed0.log.drop_times)
    # 30 Hz for 3 s: 90 control steps, one log row each, of -y's default 2 planner iterations
    assert seed0.planner_iterations == 90 * 2
    assert len(seed0.log.times) == 90
    # the plant steps 0.01 s until it reaches k/30 s, so control steps land on the 0.01 grid at
    # ceil(k/30 / 0.01) * 0.01: 0, 0.04 (>= 0.0333), 0.07 (>= 0.0667), 0.10
    np.testing.assert_allclose(seed0.log.times[:4], [0.0, 0.04, 0.07, 0.10], rtol=0, atol=1e-9)
    assert set(seed0.log.term_costs[0]) >= {"in_hand", "orientation", "hold_ball"}


def test_more_iterations_per_step_refine_the_plan(scene):
    """Within a control step each iteration starts from the plan the previous one chose (same
    state, same time: its nominal candidate costs exactly the previous best), and the extra
    iterations change what the hand does."""
    task = RollingTask(scene)
    costs = []
    loop = ClosedLoop(task, task.planner_defaults.model_copy(update={"iterations": 3}), seed=0, nthread=1)
    iterate = loop.planner.iterate

    def recording_iterate(*args, **kwargs):
        result = iterate(*args, **kwargs)
        costs.append(result.costs)
        return result

    loop.planner.iterate = recording_iterate
    try:
        result = loop.run_lockstep(0.5)
    finally:
        loop.close()
    assert result.planner_iterations == 3 * 15 == len(costs)
    for step in range(15):
        first, second, third = costs[3 * step : 3 * step + 3]
        assert second[0] == pytest.approx(first.min(), rel=1e-9)
        assert third[0] == pytest.approx(second.min(), rel=1e-9)
    single = _run(scene, seed=0, duration=0.5, nthread=1, iterations=1)
    assert not np.allclose(result.log.array(), single.log.array())


def test_ball_stays_in_the_hand_for_three_seconds(seed0):
    assert seed0.log.drop_times == []
    assert seed0.metrics["drops_per_minute"] == 0.0


def test_reset_respects_the_tendon_constraints(scene):
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults, seed=0, nthread=1)
    try:
        loop.reset()
        # every rolling pair q_a - q_b and every 0.71 q_pip - q_dip within its +-0.001 range
        assert np.max(np.abs(loop.plant.data.ten_length)) <= 0.001 + 1e-9
    finally:
        loop.close()


def test_reset_puts_the_hand_in_the_hold_pose(scene):
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults, seed=0, nthread=1)
    try:
        loop.reset()
        np.testing.assert_allclose(scene.sensor(loop.plant.data.sensordata, "hand_qpos"), HOLD_POSE)
        np.testing.assert_allclose(loop.plant.data.ctrl, HOLD_POSE)
        # the ball starts at the target within the +-3 mm random offset
        assert np.linalg.norm(scene.sensor(loop.plant.data.sensordata, "ball_pos")) < 0.005
    finally:
        loop.close()


def test_same_seed_gives_identical_runs(scene, seed0):
    again = _run(scene, seed=0, nthread=1)  # also a different thread count than the default 2
    assert again.metrics == seed0.metrics
    np.testing.assert_array_equal(again.log.array(), seed0.log.array())
    assert again.log.drop_times == seed0.log.drop_times


def test_a_drop_is_detected_and_the_ball_reinitialised(scene):
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults, seed=0, nthread=1)
    try:
        loop.reset()
        plant = loop.plant.data
        loop._observe()  # resting in the palm: nothing to do
        assert loop.log.drop_times == []
        for _ in range(5):
            mujoco.mj_step(scene.model, plant)
        # teleport the ball 0.2 m straight down in the world (floor at -0.25): below the palm
        plant.qpos[scene.ball_qpos.start : scene.ball_qpos.start + 3] = scene.ball_rest_pos - [0.0, 0.0, 0.2]
        plant.qvel[scene.ball_qvel] = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0]
        mujoco.mj_forward(scene.model, plant)
        assert task.is_dropped(plant.sensordata)
        loop._observe()
        assert loop.log.drop_times == [pytest.approx(0.05)]  # 5 steps of 0.01 s
        # back on the target (within the +-3 mm offset), at rest
        assert np.linalg.norm(scene.sensor(plant.sensordata, "ball_pos")) < 0.005
        np.testing.assert_array_equal(plant.qvel[scene.ball_qvel], 0.0)
        loop._observe()
        assert len(loop.log.drop_times) == 1
        assert len(loop.log.drop_times) == 1
    finally:
        loop.close()


def test_a_drop_is_logged_with_why_and_over_which_edge(scene):
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults, seed=0, nthread=1)
    try:
        loop.reset()
        plant = loop.plant.data
        # the ball 7 cm toward the pinky side and a radius and a half below the palm point, falling
        below = scene.ball_rest_pos + scene.hand_to_world @ np.array([0.0, 0.07, -0.05])
        plant.qpos[scene.ball_qpos.start : scene.ball_qpos.start + 3] = below
        plant.qvel[scene.ball_qvel] = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0]
        mujoco.mj_forward(scene.model, plant)
        loop._observe()
        (drop,) = loop.log.drops
        assert (drop["reason"], drop["edge"]) == ("below the palm", "pinky side")
        assert drop["time_s"] == loop.log.drop_times[0]
        assert drop["ball_pos_m"] == pytest.approx([0.0, 0.07, -0.05], abs=1e-6)
    finally:
        loop.close()


def test_far_off_the_palm_counts_as_dropped(scene):
    task = RollingTask(scene)
    data = mujoco.MjData(scene.model)
    scene.reset(data)
    assert not task.is_dropped(data.sensordata)
    # 0.15 m sideways (hand y) at the resting height: |rel| = 0.15 > 0.12
    data.qpos[scene.ball_qpos.start : scene.ball_qpos.start + 3] = scene.ball_rest_pos + scene.hand_to_world @ [
        0.0,
        0.15,
        0.0,
    ]
    mujoco.mj_forward(scene.model, data)
    assert task.is_dropped(data.sensordata)


@pytest.mark.parametrize(("text", "key"), [("+x", "+x"), ("-y", "-y"), ("z", "+z"), (" -Z ", "-z"), ("X", "+x")])
def test_parse_axis_accepts(text, key):
    assert parse_axis(text) == key


@pytest.mark.parametrize("text", ["w", "", "+w", "xy", "--x"])
def test_parse_axis_rejects(text):
    with pytest.raises(TaskError, match="unknown axis"):
        parse_axis(text)


def test_rolling_task_axis(scene):
    np.testing.assert_array_equal(RollingTask(scene, axis="-y").axis, [0.0, -1.0, 0.0])
    np.testing.assert_array_equal(RollingTask(scene, axis="z").axis, [0.0, 0.0, 1.0])
    with pytest.raises(TaskError):
        RollingTask(scene, axis="w")


def test_the_planner_predicts_the_state_ahead_by_whole_steps(scene):
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults, seed=0, nthread=1)
    try:
        loop.reset()
        state = loop.estimator.estimate(loop.plant.observe()).state
        predicted, time = loop.planner.predict(state, 0.0, 0.05)
        steps = round(0.05 / scene.model.opt.timestep)
        assert (time, predicted[0]) == pytest.approx((steps * scene.model.opt.timestep,) * 2)
    finally:
        loop.close()


def test_the_auto_lookahead_predicts_to_when_the_plan_will_be_used(scene):
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults, seed=0, nthread=1, lookahead="auto")
    try:
        loop.reset()
        estimate = loop.estimator.estimate(loop.plant.observe())
        _, time = loop._predicted(estimate, estimate.time + 0.04)
        dt = scene.model.opt.timestep
        assert time == pytest.approx(estimate.time + round(0.04 / dt) * dt)
    finally:
        loop.close()


def test_the_sends_a_prediction_holds_are_where_the_plant_reaches_the_control_times(scene):
    # a 10-ms plant reaches the 30-Hz control times 1/30, 2/30, 3/30 s at 0.04, 0.07, 0.10 s
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults, seed=0, nthread=1)
    try:
        loop.reset()
        np.testing.assert_allclose(loop.send_times(0.0, 0.1), [0.0, 0.04, 0.07])
    finally:
        loop.close()


def test_a_planner_that_holds_sends_plans_on_the_sends_of_its_horizon(scene):
    # lock-step from 0 s with a 0.2-s horizon: the sends at 0, 0.04, 0.07, ... 0.17 s
    task = RollingTask(scene)
    config = task.planner_defaults.model_copy(update={"hold_sends": True, "horizon": 20})
    loop = ClosedLoop(task, config, seed=0, nthread=1)
    try:
        loop.reset()
        np.testing.assert_allclose(loop._rollout_sends(0.0), [0.0, 0.04, 0.07, 0.10, 0.14, 0.17])
    finally:
        loop.close()


def test_a_plan_ready_before_the_next_send_acts_from_that_send():
    assert first_send_after(10.02, (10.0, 3.0), 1 / 30) == pytest.approx(3.0 + 1 / 30)


def test_a_plan_ready_after_the_next_send_acts_from_the_one_after():
    assert first_send_after(10.04, (10.0, 3.0), 1 / 30) == pytest.approx(3.0 + 2 / 30)


@pytest.mark.parametrize("value", [-0.1, 0.6, "soon", True, float("nan")])
def test_a_bad_lookahead_is_refused(value):
    from dexmpc.planners.sampling import check_lookahead

    with pytest.raises(ValueError, match="lookahead must be 'auto' or seconds"):
        check_lookahead(value)


@pytest.fixture
def rolled(scene):
    """A rolling loop (one rollout thread) that has run 0.2 s of lock-step."""
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults, nthread=1)
    loop.run_lockstep(0.2)
    yield loop
    loop.close()


def test_a_replaced_planner_with_the_same_spline_keeps_the_plan_in_flight(rolled):
    plan = rolled.planner.nominal
    rolled.replace_planner(planner_config({"name": "mppi", "num_samples": 16}, rolled.task.planner_defaults))
    assert rolled.planner.config.name == "mppi" and rolled.planner.nominal is plan


def test_a_replaced_planner_with_other_knots_holds_the_action_being_sent(rolled):
    sent = rolled.planner.action(rolled.plant.time)
    rolled.replace_planner(planner_config({"num_knots": 3}, rolled.task.planner_defaults))
    np.testing.assert_allclose(rolled.planner.knots, np.tile(sent, (3, 1)))


def test_a_scenario_action_on_a_task_without_it_is_refused(rolled):
    with pytest.raises(TaskError, match="no scenario action 'throw'"):
        rolled.scenario_action("throw")
