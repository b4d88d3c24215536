"""`dexmpc adapt` with any planner: --planner and its flags for every run of the session, the
session's planner in its prompts and in session.json (a resume with other settings is refused)."""

from __future__ import annotations

import json

import pytest
from conftest import one_error_line

from dexmpc.cli.main import build_parser, main
from dexmpc.cli.planner_args import planner_overrides
from dexmpc.vlm.adapt import AdaptSettings, Prompts

SHORT = ["--iterations", "1", "--run-seconds", "0.3", "--video-seconds", "0.3", "--frames", "1"]
SMALL = ["--frame-size", "40x30", "--video-size", "48x36"]


@pytest.fixture(scope="module")
def mppi_session(tmp_path_factory):
    """A real offline session (one real run) with MPPI at lambda 3."""
    out = tmp_path_factory.mktemp("adapt") / "session"
    argv = ["adapt", "rolling", "--provider", "offline", *SHORT, *SMALL, "--out", str(out)]
    assert main([*argv, "--planner", "mppi", "--planner-temperature", "3"]) == 0
    return out


def test_adapt_runs_with_the_planner_and_its_settings(mppi_session):
    planner = json.loads((mppi_session / "iter_001" / "result.json").read_text())["config"]["planner"]
    assert (planner["name"], planner["temperature"]) == ("mppi", 3.0)


def test_a_resume_with_another_planner_is_refused(mppi_session, capsys):
    argv = ["adapt", "rolling", "--provider", "offline", "--out", str(mppi_session), "--resume", "--planner", "cem"]
    assert main(argv) == 2
    assert "cannot resume: the session differs in planner" in one_error_line(capsys.readouterr().err)


def test_the_prompt_tells_the_sessions_planner_settings():
    settings = AdaptSettings(task="rolling", description="roll", planner={"name": "cem", "num_samples": 16})
    assert "it samples 16 candidate" in Prompts(settings).system


def test_temperature_stays_the_proposers():
    args = build_parser().parse_args(["adapt", "rolling", "--provider", "offline", "--temperature", "0.5"])
    assert (args.temperature, planner_overrides(args)) == (0.5, {})


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--planner", "ps", "--planner-temperature", "1"], "--planner-temperature is a parameter of mppi, not of"),
        (["--planner", "cem", "--elites", "30"], "the elite count must be at most K"),
        (["--planner", "mppi", "--planner-temperature", "0"], "--planner-temperature: must be a finite number"),
    ],
)
def test_bad_planner_input_is_one_line_with_exit_2(tmp_path, capsys, flags, message):
    assert main(["adapt", "rolling", "--provider", "offline", "--out", str(tmp_path / "o"), *flags]) == 2
    assert message in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    ("planner", "words"),
    [
        ({}, "(Predictive Sampling\non the MuJoCo physics engine)"),
        ({"name": "ps"}, "and executes the first action of the candidate with the lowest cost. The cost"),
        ({"name": "mppi", "ess_fraction": 0.5}, "so that about 5 candidates carry the weight"),
        ({"name": "mppi", "temperature": 3.0}, "with lambda = 3, and executes the first action of the weighted mean"),
        ({"name": "cem", "num_elites": 4}, "(the cross-entropy method (CEM)\non the MuJoCo"),
        ({"name": "cem", "num_elites": 4}, "takes the 4 candidates with the lowest costs"),
    ],
)
def test_the_prompt_describes_the_sessions_planner(planner, words):
    settings = AdaptSettings(task="rolling", description="roll", planner=planner)
    assert words in Prompts(settings).system


def test_an_mppi_prompt_does_not_say_the_lowest_cost_candidate_is_executed():
    settings = AdaptSettings(task="rolling", description="roll", planner={"name": "mppi"})
    assert "first action of the candidate with the lowest cost" not in Prompts(settings).system
