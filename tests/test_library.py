"""Plan libraries (planners/library.py): lookup by weighted state distance, the file, the planner's
library candidates, recording them (`dexmpc library build`) and their bad input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ball_in_motion, one_error_line

from dexmpc.cli.main import main
from dexmpc.planners.library import LibraryError, PlanLibrary, load_library
from dexmpc.planners.registry import build_planner, planner_config
from dexmpc.planners.rollout_backend import get_state
from dexmpc.runtime.library_build import key_weights, record_episode
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.base import HOLD_POSE, TaskError, _library_key
from dexmpc.tasks.flipping import FlippingTask

TINY = dict(num_samples=6, num_knots=3, horizon=5, sigma=0.3)


def _fitting_library(scene, knots, keys=None, **meta):
    """A library of `knots` (N, 3, nu) that fits TINY's spline on `scene`."""
    m = scene.model
    n = len(knots)
    keys = np.zeros((n, m.nq + m.nv)) if keys is None else keys
    fits = {"num_knots": 3, "order": 0, "span_s": 5 * m.opt.timestep, "nq": m.nq, "nv": m.nv, "nu": m.nu}
    return PlanLibrary(keys, knots, np.ones(m.nq + m.nv), {**fits, **meta})


def test_nearest_gives_the_plans_of_the_nearest_keys_nearest_first():
    keys = np.array([[0.0], [1.0], [5.0], [0.75]])
    knots = np.arange(4, dtype=float).reshape(4, 1, 1)
    library = PlanLibrary(keys, knots, np.ones(1))
    np.testing.assert_array_equal(library.nearest(np.array([0.9]), 2)[:, 0, 0], [1.0, 3.0])


def test_a_coordinate_of_weight_zero_does_not_count():
    keys = np.array([[0.0, 100.0], [1.0, 0.0]])
    library = PlanLibrary(keys, np.array([[[10.0]], [[20.0]]]), np.array([1.0, 0.0]))
    assert library.nearest(np.array([0.1, 0.0]), 1)[0, 0, 0] == 10.0


def test_a_saved_library_loads_with_its_entries(tmp_path):
    library = PlanLibrary(np.eye(3), np.ones((3, 2, 4)), np.ones(3), {"task": "flipping"})
    loaded = load_library(library.save(tmp_path / "lib.npz"))
    np.testing.assert_array_equal(loaded.knots, library.knots)


def test_a_library_of_another_spline_does_not_fit(scene):
    library = _fitting_library(scene, np.zeros((1, 3, scene.model.nu)))
    with pytest.raises(LibraryError, match="num_knots = 3, this planner has 5"):
        library.check_fits(scene.model, 5, 0, 5 * scene.model.opt.timestep)


def _planner(scene, backend, seed=0, **settings):
    planner = build_planner(planner_config(settings), backend, scene.ctrl_low, scene.ctrl_high, seed=seed)
    planner.reset(HOLD_POSE, 0.0)
    return planner


def _plans(scene, count):
    """`count` distinct plans inside the control range."""
    mid = 0.5 * (scene.ctrl_low + scene.ctrl_high)
    return np.stack([np.tile(mid + 0.01 * (i + 1), (3, 1)) for i in range(count)])


def test_the_library_plan_of_the_nearest_state_is_a_candidate(scene, backend, tmp_path):
    state = get_state(scene.model, ball_in_motion(scene))
    m = scene.model
    keys = np.zeros((2, m.nq + m.nv))
    keys[0] = state[1 : 1 + m.nq + m.nv]  # entry 0 is this very state, entry 1 far from it
    keys[1] = keys[0] + 1.0
    path = _fitting_library(scene, _plans(scene, 2), keys).save(tmp_path / "lib.npz")
    planner = _planner(scene, backend, library=str(path), library_candidates=1, **TINY)
    costs = np.ones(TINY["num_samples"])
    costs[-1] = 0.0  # the last candidate, the library's, is the cheapest
    planner.iterate(state, 0.0, lambda sensordata: costs)
    np.testing.assert_allclose(planner.knots, _plans(scene, 2)[0], atol=1e-3)  # stored as float16


def test_library_candidates_leave_the_sampled_ones_as_they_were(scene, backend, tmp_path):
    state = get_state(scene.model, ball_in_motion(scene))
    path = _fitting_library(scene, _plans(scene, 3)).save(tmp_path / "lib.npz")
    with_library = _planner(scene, backend, seed=3, library=str(path), library_candidates=2, **TINY)
    without = _planner(scene, backend, seed=3, **TINY)
    _, sampled = without.sample(0.0)
    costs = np.ones(TINY["num_samples"])
    costs[2] = 0.0
    with_library.iterate(state, 0.0, lambda sensordata: costs)
    np.testing.assert_array_equal(with_library.knots, sampled[2])


def test_flipping_weighs_the_balls_position_over_its_turn():
    weights = FlippingTask.library_key
    assert weights["ball_orientation"] == 0.0 and weights["ball_position"] > 1.0


def test_key_weights_put_the_balls_parts_on_its_free_joint(scene):
    weights = key_weights(scene.model, {"ball_orientation": 0.0})
    ball = scene.model.joint("ball").qposadr[0]
    np.testing.assert_array_equal(weights[ball + 3 : ball + 7], 0.0)


def test_a_library_table_with_an_unknown_part_is_refused():
    with pytest.raises(TaskError, match="a table of ball_position"):
        _library_key({"ball_colour": 1.0}, "flipping defaults [library]")


def test_recording_keeps_one_plan_per_control_period():
    spec = RunSpec("flipping", duration=0.5, nthread=1, planner={"num_samples": 3, "horizon": 5, "iterations": 1})
    recorded = record_episode(spec)
    assert recorded.keys.shape[0] == recorded.knots.shape[0] == 15


def test_a_built_library_seeds_a_run(tmp_path):
    small = ["--samples", "4", "--horizon", "5", "--plan-iterations", "1"]
    path = tmp_path / "flip.npz"
    assert main(["library", "build", "flipping", "--out", str(path), "--seeds", "5", "--duration", "0.3", *small]) == 0
    seeded = ["--library", str(path), "--library-candidates", "2"]
    assert main(["run", "flipping", "--duration", "0.3", "--nthread", "1", *seeded, *small]) == 0


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--library-candidates", "2"], "library_candidates=2 needs a plan library"),
        (["--library", "LIB", "--library-candidates", "4"], "must be below num_samples=4"),
        (["--library", "MISSING", "--library-candidates", "1"], "no plan library at"),
        (["--library", "LIB", "--library-candidates", "1", "--horizon", "9"], "span 0.05 s, this planner's 0.09 s"),
    ],
)
def test_bad_library_settings_are_one_line_errors(scene, tmp_path, capsys, flags, message):
    lib = _fitting_library(scene, _plans(scene, 1)).save(tmp_path / "lib.npz")
    flags = [str(lib) if f == "LIB" else str(tmp_path / "none.npz") if f == "MISSING" else f for f in flags]
    small = ["--samples", "4", "--knots", "3", "--order", "0", "--horizon", "5"]
    args = ["run", "rolling", "--duration", "0.1", *small, *flags]
    assert main(args) == 2
    assert message in one_error_line(capsys.readouterr().err)


def test_an_unreadable_library_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_text("not a library")
    assert main(["run", "rolling", "--duration", "0.1", "--library", str(bad), "--library-candidates", "1"]) == 2
    assert "is not a readable plan library" in one_error_line(capsys.readouterr().err)
