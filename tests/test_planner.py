"""Predictive sampling and the rollout backend on the real rolling scene."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from conftest import ball_in_motion

from dexmpc.planners import spline
from dexmpc.planners.predictive_sampling import PlannerConfig, PredictiveSampling
from dexmpc.planners.rollout_backend import RolloutBackend, get_state, set_state
from dexmpc.tasks.base import HOLD_POSE
from dexmpc.tasks.rolling import RollingTask


@pytest.fixture
def start_state(scene):
    return ball_in_motion(scene)


def _planner(scene, backend, seed=0, **cfg) -> PredictiveSampling:
    return PredictiveSampling(PlannerConfig(**cfg), backend, scene.ctrl_low, scene.ctrl_high, seed=seed)


# ---------------------------------------------------------------- sampling


def test_noise_statistics_from_a_mid_range_nominal(scene, backend):
    sigma = 0.1
    planner = _planner(scene, backend, num_samples=2001, num_knots=5, sigma=sigma)
    mid = 0.5 * (scene.ctrl_low + scene.ctrl_high)
    planner.reset(mid, 0.0)
    _, cand = planner.sample(0.0)
    assert cand.shape == (2001, 5, 11)
    dev = (cand[1:] - mid).reshape(-1, 11)  # 10000 draws per actuator
    # std = sigma * half the range: e.g. thumb_cmc 0.1 * 0.5 * 2.27 = 0.1135; the limits are 10 std
    # away, so no clamping
    expected_std = sigma * 0.5 * (scene.ctrl_high - scene.ctrl_low)
    np.testing.assert_allclose(expected_std[0], 0.1135)
    np.testing.assert_allclose(dev.std(axis=0), expected_std, rtol=0.04)
    # mean within 5 standard errors (std / sqrt(10000) = std / 100)
    assert np.all(np.abs(dev.mean(axis=0)) < 0.05 * expected_std)
    # independent across knots: correlation of knot 0 and knot 1 noise ~ 0
    a, b = (cand[1:, 0, :] - mid).ravel(), (cand[1:, 1, :] - mid).ravel()
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.05


@pytest.mark.parametrize("rho", [0.0, 0.8])
def test_noise_correlation_shares_noise_across_actuators_and_keeps_each_ones_spread(scene, backend, rho):
    sigma = 0.1
    planner = _planner(scene, backend, num_samples=2001, num_knots=5, sigma=sigma, noise_correlation=rho)
    mid = 0.5 * (scene.ctrl_low + scene.ctrl_high)
    planner.reset(mid, 0.0)
    _, cand = planner.sample(0.0)
    expected_std = sigma * 0.5 * (scene.ctrl_high - scene.ctrl_low)
    unit = ((cand[1:] - mid) / expected_std).reshape(-1, 11)  # N(0, 1) per actuator
    np.testing.assert_allclose(unit.std(axis=0), 1.0, rtol=0.04)
    corr = np.corrcoef(unit.T)
    off_diagonal = corr[~np.eye(11, dtype=bool)]
    # 10000 draws: the sample correlation is within ~0.04 of rho for every actuator pair
    np.testing.assert_allclose(off_diagonal, rho, atol=0.04)
    # still independent across knots
    a, b = unit.reshape(2000, 5, 11)[:, 0].ravel(), unit.reshape(2000, 5, 11)[:, 1].ravel()
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.05


def test_shared_noise_actuators_limits_the_common_draw_to_those_actuators(scene, backend):
    sigma, rho, fingers = 0.1, 0.8, (3, 4, 5, 6, 7, 8, 9, 10)
    planner = _planner(
        scene, backend, num_samples=2001, sigma=sigma, noise_correlation=rho, shared_noise_actuators=fingers
    )
    mid = 0.5 * (scene.ctrl_low + scene.ctrl_high)
    planner.reset(mid, 0.0)
    _, cand = planner.sample(0.0)
    expected_std = sigma * 0.5 * (scene.ctrl_high - scene.ctrl_low)
    unit = ((cand[1:] - mid) / expected_std).reshape(-1, 11)
    np.testing.assert_allclose(unit.std(axis=0), 1.0, rtol=0.04)  # every spread unchanged
    corr = np.corrcoef(unit.T)
    inside = np.ix_(fingers, fingers)
    np.testing.assert_allclose(corr[inside][~np.eye(len(fingers), dtype=bool)], rho, atol=0.04)
    thumb = (0, 1, 2)
    np.testing.assert_allclose(corr[np.ix_(thumb, fingers)], 0.0, atol=0.04)  # the thumb stays independent
    np.testing.assert_allclose(corr[np.ix_(thumb, thumb)][~np.eye(3, dtype=bool)], 0.0, atol=0.04)


def test_shared_noise_actuators_are_checked():
    with pytest.raises(ValueError, match="unique"):
        PlannerConfig(shared_noise_actuators=(3, 3))
    with pytest.raises(ValueError, match="greater than or equal to 0"):
        PlannerConfig(shared_noise_actuators=(-1,))


def test_shared_noise_actuators_beyond_the_model_are_refused(scene, backend):
    with pytest.raises(ValueError, match="only 11 actuators"):
        _planner(scene, backend, noise_correlation=0.5, shared_noise_actuators=(3, 11))


def test_zero_noise_correlation_draws_the_same_samples_as_before_it_existed(scene, backend):
    """rho = 0 must not consume extra random numbers, so older seeded runs reproduce."""
    planner = _planner(scene, backend, seed=3, num_samples=6, sigma=0.2)
    planner.reset(HOLD_POSE, 0.0)
    _, cand = planner.sample(0.0)
    rng = np.random.default_rng(3)
    noise = rng.standard_normal((5, 5, 11)) * 0.2 * 0.5 * (scene.ctrl_high - scene.ctrl_low)
    expected = np.clip(HOLD_POSE + noise, scene.ctrl_low, scene.ctrl_high)
    np.testing.assert_allclose(cand[1:], expected)


def test_same_seed_same_samples(scene, backend):
    p1 = _planner(scene, backend, seed=7, num_samples=8)
    p2 = _planner(scene, backend, seed=7, num_samples=8)
    p3 = _planner(scene, backend, seed=8, num_samples=8)
    for p in (p1, p2, p3):
        p.reset(HOLD_POSE, 0.0)
    c1, c2, c3 = p1.sample(0.0)[1], p2.sample(0.0)[1], p3.sample(0.0)[1]
    np.testing.assert_array_equal(c1, c2)
    assert not np.array_equal(c1[1:], c3[1:])


def test_clamping_to_ctrl_limits_with_a_nominal_at_the_limit(scene, backend):
    planner = _planner(scene, backend, num_samples=1001, sigma=10.0)
    planner.reset(scene.ctrl_high + 1.0, 0.0)  # reset clamps too
    np.testing.assert_array_equal(planner.knots, np.tile(scene.ctrl_high, (5, 1)))
    _, cand = planner.sample(0.0)
    assert np.all(cand >= scene.ctrl_low) and np.all(cand <= scene.ctrl_high)
    # noise std = 10 * half range = 5 ranges: clamped to high when z > 0 (p = 0.5), to low when
    # z < -0.2 (p = Phi(-0.2) = 0.42)
    at_high = np.mean(cand[1:] == scene.ctrl_high)
    at_low = np.mean(cand[1:] == scene.ctrl_low)
    assert 0.47 < at_high < 0.53
    assert 0.39 < at_low < 0.45


def test_candidate_zero_is_the_retimed_nominal(scene, backend):
    rng = np.random.default_rng(1)
    for order in (0, 1, 2, 3):
        planner = _planner(scene, backend, order=order, num_samples=6, num_knots=5, horizon=25)
        planner.reset(HOLD_POSE, 0.0)
        planner.nominal = (planner.knot_times, rng.uniform(scene.ctrl_low, scene.ctrl_high, size=(5, 11)))
        old_times, old_knots = planner.knot_times.copy(), planner.knots.copy()
        times, cand = planner.sample(0.1)
        want = spline.evaluate(old_times, old_knots[None], times, order)[0]
        if order <= 1:
            # hold / linear interpolation of in-range knots stays in range: no clamping at all
            assert np.all((want >= scene.ctrl_low) & (want <= scene.ctrl_high))
        # quadratic / cubic re-timing can overshoot the limits; candidate 0 is then clamped like
        # every other candidate
        np.testing.assert_array_equal(cand[0], np.clip(want, scene.ctrl_low, scene.ctrl_high))
        assert not np.array_equal(cand[1], cand[0])


def test_retiming_by_one_knot_shifts_a_zero_order_nominal(scene, backend):
    # H = 25 steps * 0.01 s = 0.25 s, S = 5: knots every 0.0625 s (exact in binary).
    # Re-timed at t = 0.0625 the knots sit at 0.0625 .. 0.3125; zero-order hold gives old knots
    # 1, 2, 3, 4 and, past the end (0.3125 > 0.25), the held last knot 4 again.
    planner = _planner(scene, backend, order=0, num_samples=3, num_knots=5, horizon=25)
    planner.reset(HOLD_POSE, 0.0)
    np.testing.assert_array_equal(planner.knot_times, [0.0, 0.0625, 0.125, 0.1875, 0.25])
    planner.nominal = (planner.knot_times, np.linspace(scene.ctrl_low, scene.ctrl_high, 5))
    old = planner.knots.copy()
    times, cand = planner.sample(0.0625)
    np.testing.assert_array_equal(times, [0.0625, 0.125, 0.1875, 0.25, 0.3125])
    np.testing.assert_array_equal(cand[0], old[[1, 2, 3, 4, 4]])


# ---------------------------------------------------------------- iterate


def test_iterate_retimes_the_knots(scene, backend, start_state):
    planner = _planner(scene, backend, num_samples=4, num_knots=5, horizon=25)
    planner.reset(HOLD_POSE, 0.0)
    task = RollingTask(scene)
    state = get_state(scene.model, start_state)
    planner.iterate(state, 0.5, task.objective)
    # 0.5 + k * 0.25 / 4
    np.testing.assert_allclose(planner.knot_times, [0.5, 0.5625, 0.625, 0.6875, 0.75], rtol=0, atol=1e-12)
    planner.iterate(state, 0.6, task.objective)
    np.testing.assert_allclose(planner.knot_times, 0.6 + np.arange(5) * 0.0625, rtol=0, atol=1e-12)


def test_a_plan_made_for_a_later_start_leaves_the_earlier_sends_to_the_plan_it_replaced(scene, backend, start_state):
    # real time plans from a predicted later start; ready before it, the sends in between are
    # still the replaced plan's, as the prediction it was planned from assumed
    planner = _planner(scene, backend, order=0, num_samples=4, num_knots=3, horizon=10)
    planner.reset(HOLD_POSE, 0.0)
    held = planner.action(0.0)
    planner.iterate(get_state(scene.model, start_state), 0.1, RollingTask(scene).objective)
    np.testing.assert_array_equal(planner.action(0.05), held)
    np.testing.assert_array_equal(planner.action(0.1), planner.knots[0])


def test_a_prediction_rolls_out_what_is_in_effect(scene, backend, start_state):
    # predicting from before the newest plan's start: the replaced plan up to that start, then it
    planner = _planner(scene, backend, order=0, num_samples=4, num_knots=3, horizon=10)
    planner.reset(HOLD_POSE, 0.0)
    state = get_state(scene.model, start_state)
    planner.iterate(state, 0.03, RollingTask(scene).objective)
    times = np.arange(5) * scene.model.opt.timestep  # 0.00 .. 0.04
    held = np.clip(HOLD_POSE, scene.ctrl_low, scene.ctrl_high)
    want = np.where((times < 0.03 - 1e-9)[:, None], held, planner.knots[0])
    np.testing.assert_array_equal(planner.controls(times), want)
    states, _ = backend.run(state, want[None])
    predicted, _ = planner.predict(state, 0.0, 0.05)
    np.testing.assert_array_equal(predicted, states[0, -1])


def test_a_prediction_holds_each_send_until_the_next(scene, backend, start_state):
    # what a control loop sends: the plan's value at each send, held, not the plan at every step
    planner = _planner(scene, backend, order=1, num_samples=4, num_knots=3, horizon=10)
    planner.reset(HOLD_POSE, 0.0)
    planner.nominal = (planner.knot_times, np.linspace(scene.ctrl_low, scene.ctrl_high, 3))
    state = get_state(scene.model, start_state)
    held = planner.controls(np.array([0.0, 0.0, 0.0, 0.03, 0.03, 0.03]))
    states, _ = backend.run(state, held[None])
    predicted, _ = planner.predict(state, 0.0, 0.06, sends=np.array([0.0, 0.03]))
    np.testing.assert_array_equal(predicted, states[0, -1])


def test_rollouts_given_the_sends_hold_each_sends_control(scene, backend, start_state):
    # each candidate is costed on what the plant would get: its value at each send, held
    cfg = dict(order=1, num_samples=4, num_knots=3, horizon=6)
    planner, twin = _planner(scene, backend, seed=5, **cfg), _planner(scene, backend, seed=5, **cfg)
    for p in (planner, twin):
        p.reset(HOLD_POSE, 0.0)
    knot_times, candidates = twin.sample(0.0)
    rolled = []
    run = backend.run
    backend.run = lambda state, controls: rolled.append(controls.copy()) or run(state, controls)
    try:
        planner.iterate(
            get_state(scene.model, start_state), 0.0, RollingTask(scene).objective, sends=np.array([0.0, 0.04])
        )
    finally:
        del backend.run
    held = np.array([0.0, 0.0, 0.0, 0.0, 0.04, 0.04])
    np.testing.assert_array_equal(rolled[0], spline.evaluate(knot_times, candidates, held, 1))


def test_reset_forgets_the_replaced_plan(scene, backend, start_state):
    planner = _planner(scene, backend, order=0, num_samples=4, num_knots=3, horizon=10)
    planner.reset(HOLD_POSE, 0.0)
    planner.iterate(get_state(scene.model, start_state), 0.1, RollingTask(scene).objective)
    planner.reset(scene.ctrl_low, 0.2)
    np.testing.assert_array_equal(planner.action(0.15), scene.ctrl_low)  # before the start: held


def test_chosen_cost_never_exceeds_the_nominal_and_new_nominal_is_the_best(scene, backend, start_state):
    task = RollingTask(scene)
    cfg = dict(order=1, num_samples=12, num_knots=4, horizon=20, sigma=0.2)
    planner = _planner(scene, backend, seed=3, **cfg)
    twin = _planner(scene, backend, seed=3, **cfg)  # same rng: reproduces the candidates
    planner.reset(HOLD_POSE, 0.0)
    twin.reset(HOLD_POSE, 0.0)
    data = start_state
    period = 1.0 / 30.0
    improved = 0
    for k in range(5):
        now = k * period
        state = get_state(scene.model, data)
        _, cand = twin.sample(now)
        result = planner.iterate(state, now, task.objective)
        assert result.costs.shape == (12,)
        assert np.all(np.isfinite(result.costs))
        assert result.costs[result.best] <= result.costs[0]
        assert result.costs[result.best] == result.costs.min()
        improved += result.best != 0
        np.testing.assert_array_equal(planner.knots, cand[result.best])
        twin.nominal = (planner.knot_times.copy(), planner.knots.copy())
        # re-planning from the same state and time: candidate 0 is the new nominal, and the
        # deterministic model gives it exactly the cost it was chosen with
        again = _planner(scene, backend, seed=99, **cfg)
        again.nominal = (planner.knot_times.copy(), planner.knots.copy())
        assert again.iterate(state, now, task.objective).costs[0] == result.costs[result.best]
        # advance the "plant" one control period with the planner's action
        data.ctrl[:] = planner.action(now)
        for _ in range(3):
            mujoco.mj_step(scene.model, data)
    assert improved > 0  # sampling found something better than the nominal at least once


def test_nan_costs_become_inf_and_are_never_chosen(scene, backend, start_state):
    cfg = dict(order=0, num_samples=6, num_knots=3, horizon=5)
    planner = _planner(scene, backend, seed=5, **cfg)
    twin = _planner(scene, backend, seed=5, **cfg)
    planner.reset(HOLD_POSE, 0.0)
    twin.reset(HOLD_POSE, 0.0)
    _, cand = twin.sample(0.0)

    def cost(sensordata):
        assert sensordata.shape[:2] == (6, 5)
        return np.array([3.0, np.nan, 2.0, np.nan, 2.5, np.nan])

    result = planner.iterate(get_state(scene.model, start_state), 0.0, cost)
    np.testing.assert_array_equal(result.costs, [3.0, np.inf, 2.0, np.inf, 2.5, np.inf])
    assert result.best == 2
    np.testing.assert_array_equal(planner.knots, cand[2])


def test_all_nan_costs_keep_the_retimed_nominal(scene, backend, start_state):
    planner = _planner(scene, backend, order=0, num_samples=4, num_knots=3, horizon=5)
    planner.reset(HOLD_POSE, 0.0)
    before = planner.knots.copy()
    result = planner.iterate(get_state(scene.model, start_state), 0.0, lambda sd: np.full(len(sd), np.nan))
    assert np.all(np.isinf(result.costs))
    np.testing.assert_array_equal(planner.knots, before)  # same time, so re-timing changes nothing


# ---------------------------------------------------------------- rollout backend


def test_rollout_shapes_and_buffer_reuse(scene, backend, start_state):
    x0 = get_state(scene.model, start_state)
    assert x0.shape == (backend.nstate,)
    controls = np.tile(HOLD_POSE, (3, 7, 1))
    states, sensors = backend.run(x0, controls)
    assert states.shape == (3, 7, backend.nstate)
    assert sensors.shape == (3, 7, scene.model.nsensordata)
    states2, _ = backend.run(x0, controls)
    assert states2 is states  # documented: same-shape calls reuse the output buffers


def test_rollout_is_deterministic(scene, start_state):
    x0 = get_state(scene.model, start_state)
    rng = np.random.default_rng(0)
    controls = rng.uniform(scene.ctrl_low, scene.ctrl_high, size=(4, 15, 11))
    with RolloutBackend(scene.model, nthread=2) as two, RolloutBackend(scene.model, nthread=1) as one:
        s1, d1 = (a.copy() for a in two.run(x0, controls))
        s2, d2 = (a.copy() for a in two.run(x0, controls))
        s3, d3 = (a.copy() for a in one.run(x0, controls))
    np.testing.assert_array_equal(s1, s2)
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(s1, s3)  # and independent of the thread count
    np.testing.assert_array_equal(d1, d3)
    assert not np.array_equal(s1[0], s1[1])  # different controls, different trajectories


def test_rollout_records_sensors_before_and_state_after_each_step(scene, backend, start_state):
    """What mujoco.rollout records, verified against manual mj_step:

    sensordata[:, t] is computed inside the (t+1)-th mj_step from the state *before* integration,
    so row 0 equals the sensors of the initial state after mj_forward; state[:, t] is the state
    *after* that step (time (t+1) dt).
    """
    model = scene.model
    x0 = get_state(model, start_state)
    sens0 = start_state.sensordata.copy()
    controls = np.tile(HOLD_POSE, (2, 4, 1))
    states, sensors = (a.copy() for a in backend.run(x0, controls))
    for k in range(2):
        np.testing.assert_array_equal(sensors[k, 0], sens0)
    np.testing.assert_allclose(states[0, :, 0], [0.01, 0.02, 0.03, 0.04], rtol=0, atol=1e-12)

    data = mujoco.MjData(model)
    set_state(model, data, x0)
    for t in range(4):
        data.ctrl[:] = controls[0, t]
        mujoco.mj_forward(model, data)
        np.testing.assert_array_equal(sensors[0, t], data.sensordata)
        mujoco.mj_step(model, data)
        np.testing.assert_array_equal(states[0, t], get_state(model, data))
