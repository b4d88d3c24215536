"""The sampling base with MPPI and CEM beside Predictive Sampling, on the real rolling scene; choosing
a planner by name (TOML, flags) and its bad input. Predictive Sampling's own behaviour: test_planner.py;
its bit-identical metrics: test_twin.py::test_the_sim_plant_reproduces_the_metrics_before_the_plant_seam."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import ball_in_motion, one_error_line

from dexmpc.cli.main import main
from dexmpc.planners.cem import CEMConfig
from dexmpc.planners.mppi import effective_sample_size, mppi_weights, temperature_for
from dexmpc.planners.registry import PLANNERS, build_planner, planner_config
from dexmpc.planners.rollout_backend import get_state
from dexmpc.runtime.episode import planner_settings
from dexmpc.runtime.evaluate import plan_episodes, run_episode
from dexmpc.tasks.base import HOLD_POSE, ConfigError
from dexmpc.tasks.rolling import RollingTask


@pytest.fixture(scope="module")
def start_state(scene):
    return get_state(scene.model, ball_in_motion(scene))


def _planner(scene, backend, seed=0, **settings):
    planner = build_planner(planner_config(settings), backend, scene.ctrl_low, scene.ctrl_high, seed=seed)
    planner.reset(HOLD_POSE, 0.0)
    return planner


def _given(costs):
    """A cost callable that returns `costs` whatever was rolled out."""
    return lambda sensordata: np.array(costs, dtype=float)


TINY = dict(num_samples=6, num_knots=3, horizon=5, sigma=0.3)


# ---------------------------------------------------------------- MPPI


def test_mppi_weights_are_the_exponential_of_the_cost_gap_over_lambda():
    w = mppi_weights(np.array([5.0, 7.0, np.inf, 6.0]), temperature=2.0)
    expected = np.array([1.0, np.exp(-1.0), 0.0, np.exp(-0.5)])
    np.testing.assert_allclose(w, expected / expected.sum())


def test_mppi_new_nominal_is_the_weighted_mean_of_the_candidates(scene, backend, start_state):
    costs = [4.0, 1.0, 2.0, np.inf, 3.0, 1.5]
    planner = _planner(scene, backend, seed=2, name="mppi", temperature=0.7, **TINY)
    twin = _planner(scene, backend, seed=2, name="mppi", temperature=0.7, **TINY)
    _, candidates = twin.sample(0.0)
    planner.iterate(start_state, 0.0, _given(costs))
    want = np.tensordot(mppi_weights(np.array(costs), 0.7), candidates, axes=1)
    np.testing.assert_allclose(planner.knots, want, rtol=0, atol=1e-12)


def test_adapted_temperature_gives_the_target_effective_sample_size():
    costs = np.random.default_rng(0).uniform(1e3, 1e6, size=40)
    lam = temperature_for(costs, 8.0)
    assert effective_sample_size(mppi_weights(costs, lam)) == pytest.approx(8.0, rel=0.02)


# ---------------------------------------------------------------- CEM


def test_cem_fits_the_mean_and_std_to_the_elites(scene, backend, start_state):
    costs = [4.0, 1.0, 2.0, np.inf, 0.5, 3.0]
    settings = dict(name="cem", num_elites=3, std_min=0.0, **TINY)
    planner, twin = _planner(scene, backend, seed=4, **settings), _planner(scene, backend, seed=4, **settings)
    _, candidates = twin.sample(0.0)
    planner.iterate(start_state, 0.0, _given(costs))
    elites = candidates[[4, 1, 2]]
    np.testing.assert_allclose(planner.knots, elites.mean(axis=0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(planner.std, elites.std(axis=0), rtol=0, atol=1e-12)


def test_cem_std_never_falls_below_its_floor(scene, backend, start_state):
    planner = _planner(scene, backend, name="cem", num_elites=1, std_min=0.05, **TINY)
    planner.iterate(start_state, 0.0, _given([3.0, 1.0, 2.0, 4.0, 5.0, 6.0]))  # one elite: its std is 0
    np.testing.assert_allclose(planner.std, np.tile(0.05 * 0.5 * (scene.ctrl_high - scene.ctrl_low), (3, 1)))


def test_cem_smoothing_keeps_that_share_of_the_previous_mean(scene, backend, start_state):
    settings = dict(name="cem", num_elites=2, smoothing=0.25, **TINY)
    planner, twin = _planner(scene, backend, seed=1, **settings), _planner(scene, backend, seed=1, **settings)
    _, candidates = twin.sample(0.0)
    planner.iterate(start_state, 0.0, _given([6.0, 1.0, 5.0, 2.0, 4.0, 3.0]))
    want = 0.25 * candidates[0] + 0.75 * candidates[[1, 3]].mean(axis=0)
    np.testing.assert_allclose(planner.knots, want, rtol=0, atol=1e-12)


def test_cem_samples_with_its_std_from_sigma_at_reset(scene, backend):
    planner = _planner(scene, backend, name="cem", num_samples=2001, num_elites=2, sigma=0.1)
    mid = 0.5 * (scene.ctrl_low + scene.ctrl_high)
    planner.reset(mid, 0.0)
    _, candidates = planner.sample(0.0)
    spread = (candidates[1:] - mid).reshape(-1, scene.model.nu).std(axis=0)
    np.testing.assert_allclose(spread, 0.1 * 0.5 * (scene.ctrl_high - scene.ctrl_low), rtol=0.04)


# ---------------------------------------------------------------- all planners


@pytest.mark.parametrize("name", list(PLANNERS))
def test_candidate_zero_is_the_retimed_nominal(scene, backend, name):
    planner = _planner(scene, backend, name=name, **TINY)
    _, candidates = planner.sample(0.0)
    np.testing.assert_array_equal(candidates[0], np.tile(HOLD_POSE, (3, 1)))


@pytest.mark.parametrize("name", list(PLANNERS))
def test_all_diverged_keeps_the_retimed_nominal(scene, backend, start_state, name):
    planner = _planner(scene, backend, name=name, **TINY)
    result = planner.iterate(start_state, 0.0, lambda sd: np.full(len(sd), np.nan))
    assert np.all(np.isinf(result.costs))
    np.testing.assert_array_equal(planner.knots, np.tile(HOLD_POSE, (3, 1)))


def test_a_rollout_whose_state_blows_up_or_turns_nan_costs_inf():
    from dexmpc.planners.sampling import DIVERGED_STATE, _rollout_costs

    states = np.zeros((4, 3, 5))
    states[..., 0] = 1e6  # column 0 is the time: never a divergence
    states[1, 2, 3] = 2 * DIVERGED_STATE
    states[2, 0, 1] = -2 * DIVERGED_STATE
    states[3, 1, 4] = np.nan
    costs = _rollout_costs(lambda sd: np.arange(1.0, 5.0), states, np.zeros((4, 3, 2)))
    np.testing.assert_array_equal(costs, [1.0, np.inf, np.inf, np.inf])


@pytest.mark.parametrize("name", list(PLANNERS))
def test_each_planner_lowers_the_cost_of_its_nominal_on_a_small_rolling_problem(scene, backend, start_state, name):
    """Eight iterations from one state and time: the nominal (candidate 0) ends cheaper than it began."""
    task = RollingTask(scene)
    planner = _planner(scene, backend, seed=0, name=name, num_samples=12, num_knots=3, horizon=15, sigma=0.3)
    first = planner.iterate(start_state, 0.0, task.objective).costs[0]
    for _ in range(7):
        last = planner.iterate(start_state, 0.0, task.objective).costs[0]
    assert last < first


# ---------------------------------------------------------------- by name


def test_another_planner_keeps_the_tasks_shared_settings():
    base = RollingTask.defaults_for(axis="-y")[1]  # sigma 0.331, 2 iterations
    mppi = planner_settings(base, {"name": "mppi", "temperature": 5.0}, None)
    assert (mppi.name, mppi.sigma, mppi.iterations, mppi.temperature) == ("mppi", 0.331, 2, 5.0)


def test_a_task_declares_its_default_planner_as_data(tmp_path):
    path = tmp_path / "rolling_cem.toml"
    path.write_text('[planner]\nname = "cem"\nnum_elites = 2\n')

    class CEMRolling(RollingTask):
        name = "rolling_cem_test"
        defaults_file = path

    want = planner_config({"name": "cem", "num_elites": 2}, RollingTask.planner_defaults)
    assert isinstance(want, CEMConfig) and CEMRolling.planner_defaults == want


def test_a_weights_file_planner_table_reaches_the_run_json(tmp_path):
    weights, out = tmp_path / "w.toml", tmp_path / "out.json"
    weights.write_text('[planner]\nname = "mppi"\nnum_samples = 4\n')
    argv = ["run", "rolling", "--duration", "0.1", "--weights", str(weights), "--temperature", "3", "--json", str(out)]
    assert main(argv) == 0
    planner = json.loads(out.read_text())["config"]["planner"]
    assert (planner["name"], planner["num_samples"], planner["temperature"]) == ("mppi", 4, 3.0)


def test_the_run_json_records_the_planner_chosen_by_flag(tmp_path):
    out = tmp_path / "out.json"
    assert main(["run", "rolling", "--duration", "0.1", "--planner", "cem", "--elites", "4", "--json", str(out)]) == 0
    planner = json.loads(out.read_text())["config"]["planner"]
    assert (planner["name"], planner["num_elites"], planner["std_min"]) == ("cem", 4, 0.02)


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--planner", "pso"], "invalid choice: 'pso'"),
        (["--planner", "ps", "--temperature", "1"], "--temperature is a parameter of mppi, not of --planner ps"),
        (["--planner", "mppi", "--elites", "2"], "--elites is a parameter of cem, not of --planner mppi"),
        (["--temperature", "1"], "temperature is a parameter of mppi, not of ps"),
        (["--planner", "mppi", "--temperature", "0"], "--temperature: must be a finite number in (0, 1e+12]"),
        (["--planner", "mppi", "--temperature", "-1"], "--temperature: must be a finite number in (0, 1e+12]"),
        (["--planner", "cem", "--elites", "11"], "the elite count must be at most K, num_samples = 10 (got 11)"),
        (["--planner", "cem", "--samples", "2"], "the elite count must be at most K, num_samples = 2 (got 3)"),
    ],
)
def test_bad_planner_input_is_one_line_and_exit_2(capsys, argv, says):
    assert main(["run", "rolling", "--duration", "0.1", *argv]) == 2
    assert says in one_error_line(capsys.readouterr().err)


def test_a_bad_planner_in_a_tasks_data_is_a_config_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[planner]\nname = "mppi"\nnum_elites = 2\n')
    with pytest.raises(ConfigError, match="num_elites is a parameter of cem, not of mppi"):

        class BadPlanner(RollingTask):
            name = "bad_planner_test"
            defaults_file = path


def test_eval_runs_its_episodes_with_the_planner_named():
    (spec,) = plan_episodes(["flipping"], duration=0.1, planner={"name": "cem"})
    assert run_episode(spec)["result"]["config"]["planner"]["name"] == "cem"


def test_a_bad_planner_table_in_an_eval_weights_file_fails_before_any_run(tmp_path, capsys):
    weights = tmp_path / "w.toml"
    weights.write_text('[planner]\nname = "pso"\n')
    assert main(["eval", "--tasks", "flipping", "--weights", f"flipping={weights}", "--out", str(tmp_path / "o")]) == 2
    assert "unknown planner 'pso'" in one_error_line(capsys.readouterr().err)
