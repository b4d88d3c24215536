"""`dexmpc search` where the controller will run: a twin plant, the paper's sensing, a calibrated
planning model (`environment`), and seeds that leave out the one reported (`first_seed`)."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import one_error_line, rolling_search_settings, search_study
from search_fakes import fake_eval

from dexmpc.cli.main import main
from dexmpc.cost.weights import ConfigError
from dexmpc.plants.twin import PlantSpec
from dexmpc.runtime.spec import environment_options, environment_record
from dexmpc.tuning.search import SETTINGS_ATTR, SearchSettings, finished_trials, run_search

optuna = pytest.importorskip("optuna")

ONE_POINT = {"weights": {"orientation": {"values": [20]}}}
TWO_POINTS = {"weights": {"orientation": {"values": [5, 20]}}}
PERTURBED_MARKERS = environment_record(PlantSpec("perturbed", perturb={"friction": 0.7}), "markers")


def settings(tmp_path: Path, space: dict = TWO_POINTS, **over) -> SearchSettings:
    return rolling_search_settings(tmp_path, space, **over)


@pytest.fixture(scope="module")
def twin_trial(tmp_path_factory):
    """A real one-evaluation search (real rollouts) on a perturbed twin with the paper's sensing,
    seeds 3 and 4."""
    s = settings(tmp_path_factory.mktemp("twin"), ONE_POINT, seeds=2, first_seed=3, environment=PERTURBED_MARKERS)
    run_search(s)
    (trial,) = finished_trials(search_study(s))
    return trial


def test_the_environment_record_round_trips_to_the_same_plant():
    plant = environment_options(PERTURBED_MARKERS)["plant"]
    assert (plant.name, dict(plant.perturb)) == ("perturbed", {"friction": 0.7})


def test_a_search_runs_its_evaluations_on_the_environments_plant(twin_trial):
    assert twin_trial.user_attrs["plant"]["name"] == "perturbed"


def test_a_search_feeds_its_evaluations_the_environments_sensing(twin_trial):
    assert twin_trial.user_attrs["plant"]["feedback"]["name"] == "markers"


def test_a_search_runs_the_seeds_from_first_seed(twin_trial):
    assert twin_trial.user_attrs["seeds_run"] == [3, 4]


def test_a_resume_in_another_environment_is_refused(tmp_path):
    run_search(settings(tmp_path, budget=1, environment=PERTURBED_MARKERS), fn=fake_eval)
    with pytest.raises(ConfigError, match="environment"):
        run_search(settings(tmp_path, budget=2), fn=fake_eval)


def test_a_resume_from_another_first_seed_is_refused(tmp_path):
    run_search(settings(tmp_path, budget=1, first_seed=1), fn=fake_eval)
    with pytest.raises(ConfigError, match="first_seed"):
        run_search(settings(tmp_path, budget=2), fn=fake_eval)


def test_a_search_on_our_model_from_seed_0_records_neither(tmp_path):
    s = settings(tmp_path, budget=1)
    run_search(s, fn=fake_eval)
    recorded = search_study(s).user_attrs[SETTINGS_ATTR]
    assert "environment" not in recorded and "first_seed" not in recorded


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--plant", "official"], "needs --plant-model-path"),
        (["--plant", "official", "--plant-model-path", "/nonexistent/faive_hand.xml"], "not found"),
        (["--plant", "perturbed", "--perturb", "friction=99"], "friction"),
        (["--hand-params", "/nonexistent/params.toml"], "params.toml"),
        (["--occlusion", "0.2"], "only used with --feedback markers"),
    ],
)
def test_bad_environment_input_is_one_line_with_exit_2(tmp_path, capsys, flags, message):
    out = tmp_path / "out"
    code = main(["search", "rolling", "--duration", "0.1", "--out", str(out), *flags])
    assert code == 2
    assert message in one_error_line(capsys.readouterr().err)
    assert not (out / "search.db").exists()


def test_the_best_weights_file_says_where_they_were_tuned(tmp_path):
    s = settings(tmp_path, budget=1, first_seed=1, seeds=2, environment=PERTURBED_MARKERS)
    run_search(s, fn=fake_eval)
    header = (s.out / "best_weights.toml").read_text()
    assert "plant perturbed" in header and "feedback markers" in header and "(1-2)" in header
