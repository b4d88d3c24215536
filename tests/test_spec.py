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
