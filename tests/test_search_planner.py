"""`dexmpc search` with any planner: --planner and its flags for every evaluation, [planner.NAME]
axes in a search space, the planner in the study and in best_weights.toml (issue 18)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import one_error_line, rolling_search_settings, search_study
from search_fakes import fake_eval

from dexmpc.cli.main import main
from dexmpc.cost.weights import ConfigError
from dexmpc.tuning.search import SETTINGS_ATTR, SearchSettings, finished_trials, run_search

optuna = pytest.importorskip("optuna")

ORIENTATION_GRID = {"weights": {"orientation": {"values": [5, 20]}}}
TEMPERATURE_GRID = {"planner": {"temperature": {"values": [0.5, 5.0]}}}


def settings(tmp_path: Path, space: dict, **over) -> SearchSettings:
    return rolling_search_settings(tmp_path, space, **{"workers": 2, **over})


@pytest.fixture(scope="module")
def mppi_search(tmp_path_factory):
    """A real search (real rollouts): MPPI, its temperature on a 2-point grid."""
    tmp = tmp_path_factory.mktemp("mppi")
    s = settings(tmp, TEMPERATURE_GRID, planner={"name": "mppi", "ess_fraction": 0.5})
    run_search(s)
    return s, finished_trials(search_study(s))


def test_search_with_a_planner_runs_every_trial_with_it(mppi_search):
    _, trials = mppi_search
    assert {(t.user_attrs["planner"]["name"], t.user_attrs["planner"]["ess_fraction"]) for t in trials} == {
        ("mppi", 0.5)
    }


def test_a_planner_axis_value_reaches_the_trials_planner(mppi_search):
    _, trials = mppi_search
    assert sorted(t.user_attrs["planner"]["temperature"] for t in trials) == [0.5, 5.0]


def test_best_weights_planner_table_loads_with_weights(mppi_search, tmp_path):
    s, trials = mppi_search
    best = max((t for t in trials if t.value is not None), key=lambda t: (t.value, -t.number))
    out = tmp_path / "run.json"
    weights = str(s.out / "best_weights.toml")
    assert main(["run", "rolling", "--weights", weights, "--duration", "0.1", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["config"]["planner"] == best.user_attrs["planner"]


def test_an_optimiser_samples_a_planner_axis_within_its_bounds(tmp_path):
    space = {"planner": {"sigma": {"low": 0.1, "high": 0.4}}}
    s = settings(tmp_path, space, strategy="random", budget=2)
    run_search(s)
    sigmas = [(t.params["planner.sigma"], t.user_attrs["planner"]["sigma"]) for t in finished_trials(search_study(s))]
    assert len(sigmas) == 2 and all(0.1 <= asked == ran <= 0.4 for asked, ran in sigmas)


def test_an_integer_planner_axis_is_sampled_as_integers(tmp_path):
    space = {"planner": {"num_elites": {"low": 2, "high": 5}}}
    s = settings(tmp_path, space, strategy="random", budget=4, planner={"name": "cem"})
    run_search(s, fn=fake_eval)
    elites = [t.user_attrs["planner_settings"]["num_elites"] for t in finished_trials(search_study(s))]
    assert all(isinstance(n, int) and 2 <= n <= 5 for n in elites)


def test_a_resume_with_other_planner_settings_is_refused(tmp_path):
    run_search(settings(tmp_path, ORIENTATION_GRID, planner={"name": "mppi"}), fn=fake_eval)
    with pytest.raises(ConfigError, match=r"was run with planner mppi \(this command: the task's default planner"):
        run_search(settings(tmp_path, ORIENTATION_GRID, budget=1), fn=fake_eval)


def test_a_search_with_the_default_planner_records_no_planner(tmp_path):
    """So the studies from before planners resume as they did."""
    s = settings(tmp_path, ORIENTATION_GRID, planner={"name": "ps"})
    run_search(s, fn=fake_eval)
    assert "planner" not in search_study(s).user_attrs[SETTINGS_ATTR]


def test_a_search_of_weights_alone_writes_no_planner_table(tmp_path):
    s = settings(tmp_path, ORIENTATION_GRID)
    run_search(s, fn=fake_eval)
    assert "[planner]" not in (s.out / "best_weights.toml").read_text()


@pytest.mark.parametrize(
    ("space", "flags", "message"),
    [
        (None, ["--planner", "ps", "--temperature", "1"], "--temperature is a parameter of mppi, not of --planner ps"),
        ("[planner.temperature]\nvalues = [1, 2]\n", [], "planner.temperature: temperature is a parameter of mppi"),
        ("[planner.num_elites]\nvalues = [2, 30]\n", ["--planner", "cem"], "value 30 is not valid (num_elites:"),
        ("[planner.temperature]\nvalues = [0, 1]\n", ["--planner", "mppi"], "value 0 is not valid (temperature:"),
        ("[planner.elites]\nvalues = [2, 3]\n", ["--planner", "cem"], "planner.elites: not a numeric"),
        ("[planner.num_elites]\nvalues = [2.5]\n", ["--planner", "cem"], "takes whole numbers (got 2.5)"),
        ("[planner.shared_noise_actuators]\nvalues = [1]\n", [], "not a numeric planner parameter"),
    ],
)
def test_bad_planner_input_is_one_line_with_exit_2(tmp_path, capsys, space, flags, message):
    argv = ["search", "rolling", "--duration", "0.1", "--out", str(tmp_path / "o"), *flags]
    if space is not None:
        (tmp_path / "space.toml").write_text(space)
        argv += ["--space", str(tmp_path / "space.toml")]
    assert main(argv) == 2
    assert message in one_error_line(capsys.readouterr().err)
