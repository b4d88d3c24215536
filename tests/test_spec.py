"""RunSpec: validated when built, before any scene exists; frozen."""

from __future__ import annotations

import dataclasses

import pytest

from dexmpc.cost.weights import ConfigError
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.base import TaskError


@pytest.mark.parametrize(
    ("kwargs", "error", "fragment"),
    [
        ({"task": "juggling"}, TaskError, "unknown task 'juggling'"),
        ({"task": "rolling", "duration": -1.0}, ConfigError, "positive, finite"),
        ({"task": "rolling", "duration": 1e9}, ConfigError, "at most 86400"),
        ({"task": "rolling", "model_path": "x.xml"}, ConfigError, "only used with the official model"),
        ({"task": "rolling", "video_path": "out.avi"}, ConfigError, "must end in"),
        ({"task": "rolling", "video_fps": 7}, ConfigError, "video fps must divide"),
    ],
)
def test_a_bad_spec_fails_when_built_with_one_line(kwargs, error, fragment):
    with pytest.raises(error) as caught:
        RunSpec(**kwargs)
    assert fragment in str(caught.value)
    assert "\n" not in str(caught.value)


def test_a_spec_is_frozen_and_keeps_its_own_options():
    options = {"throws": 2}
    spec = RunSpec("catching", task_options=options)
    options["throws"] = 99
    assert spec.options == {"throws": 2}
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.seed = 1  # type: ignore[misc]


def test_the_axis_is_one_of_the_task_options():
    assert RunSpec("rolling", axis="+x", task_options={"in_hand_point": (0.0, 0.0, 0.0)}).options == {
        "in_hand_point": (0.0, 0.0, 0.0),
        "axis": "+x",
    }


def test_flipping_in_real_time_plans_with_its_default_lookahead():
    from dexmpc.runtime.episode import run_lookahead

    assert run_lookahead(RunSpec("flipping", realtime=True)) == "auto"


def test_a_given_lookahead_wins_over_the_tasks():
    from dexmpc.runtime.episode import run_lookahead

    assert run_lookahead(RunSpec("flipping", realtime=True, lookahead=0.05)) == 0.05


def test_a_lookahead_of_zero_turns_the_tasks_off():
    from dexmpc.runtime.episode import run_lookahead

    assert run_lookahead(RunSpec("flipping", realtime=True, lookahead=0.0)) is None


def test_the_run_records_the_lookahead_it_plans_with():
    from dexmpc.runtime.episode import prepare

    run = prepare(RunSpec("flipping", realtime=True))
    assert (run.lookahead, run.config["lookahead"]) == ("auto", "auto")


def test_lock_step_ignores_the_tasks_real_time_lookahead():
    from dexmpc.runtime.episode import run_lookahead

    assert run_lookahead(RunSpec("flipping")) is None


def test_a_task_without_a_real_time_lookahead_plans_from_the_estimate():
    from dexmpc.runtime.episode import run_lookahead

    assert run_lookahead(RunSpec("rolling", realtime=True)) is None


def test_the_arm_turns_the_hand_alones_lookahead_off():
    from dexmpc.runtime.episode import run_lookahead

    assert run_lookahead(RunSpec("flipping_arm", realtime=True)) is None
