"""`dexmpc search`: score formulas, search-space files, resume after kill -9, failures, Ray, outputs."""

from __future__ import annotations

import csv
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from conftest import one_error_line
from search_fakes import crash_on_80, fake_eval, raise_on_5, sleep_forever

from dexmpc.cli.main import main
from dexmpc.cost.weights import ConfigError, load_cost_config
from dexmpc.tasks.rolling import RollingTask
from dexmpc.tuning.executors import LocalExecutor
from dexmpc.tuning.score import average_metrics, scored_tasks, task_score
from dexmpc.tuning.search import SearchSettings, finished_trials, run_search
from dexmpc.tuning.space import default_space_path, load_space, parse_space

optuna = pytest.importorskip("optuna")

REPO = Path(__file__).resolve().parents[1]
TASKS = ("rolling", "flipping", "flipping_arm", "catching")


def write_space(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


SMALL_GRID = """
[weights.orientation]
values = [5, 20, 80]
low = 1
high = 100
scale = "log"
[weights.hold_ball]
values = [1, 10]
"""


# --- scores ---------------------------------------------------------------------------------


def test_score_formulas_against_hand_values():
    # rolling: 1 - |w - 1| - 0.1 * drops/min
    assert task_score("rolling", {"rotational_velocity_rad_s": 0.97, "drops_per_minute": 0.6}) == pytest.approx(0.91)
    assert task_score("rolling", {"rotational_velocity_rad_s": 1.3, "drops_per_minute": 0.0}) == pytest.approx(0.7)
    assert task_score("rolling", {"rotational_velocity_rad_s": -0.5, "drops_per_minute": 2}) == pytest.approx(-0.7)
    # flipping: 1 - |h - 0.15| / 0.15 + 0.01 * flips/min - 0.05 * drops/min (the paper's two results)
    exhaustive = {"flip_height_m": 0.096, "flips_per_minute": 48, "drops_per_minute": 1}
    vlm = {"flip_height_m": 0.140, "flips_per_minute": 91, "drops_per_minute": 33}
    assert task_score("flipping", exhaustive) == pytest.approx(1 - 0.054 / 0.15 + 0.48 - 0.05)  # 1.07
    assert task_score("flipping", vlm) == pytest.approx(1 - 0.01 / 0.15 + 0.91 - 1.65)  # 0.193
    assert task_score("flipping", {"flip_height_m": None, "flips_per_minute": 0, "drops_per_minute": 2}) == (
        pytest.approx(0.0 + 0.0 - 0.1)
    )
    # flipping_arm: the 8-12 cm band is worth 1; outside it, minus the distance / 0.10 m
    arm = {"flips_per_minute": 100, "drops_per_minute": 0}
    assert task_score("flipping_arm", {**arm, "flip_height_m": 0.114}) == pytest.approx(2.0)
    assert task_score("flipping_arm", {**arm, "flip_height_m": 0.05}) == pytest.approx(1 - 0.3 + 1.0)
    assert task_score("flipping_arm", {**arm, "flip_height_m": 0.15}) == pytest.approx(1 - 0.3 + 1.0)
    # catching: the success rate
    assert task_score("catching", {"catch_success_rate": 24 / 36, "throws": 36}) == pytest.approx(2 / 3)
    assert scored_tasks() == sorted(TASKS)


def test_score_errors_and_seed_average():
    with pytest.raises(ConfigError, match="drops_per_minute"):
        task_score("rolling", {"rotational_velocity_rad_s": 1.0})
    with pytest.raises(ConfigError, match="no search score"):
        task_score("juggling", {})
    avg = average_metrics([{"a": 1.0, "b": None, "c": 2}, {"a": 3.0, "b": 4.0, "c": float("nan")}])
    assert avg == {"a": 2.0, "b": 4.0, "c": 2.0}
    # the score of averaged metrics, not the average of scores
    per_seed = [{"rotational_velocity_rad_s": w, "drops_per_minute": 0} for w in (0.5, 1.5)]
    assert task_score("rolling", average_metrics(per_seed)) == pytest.approx(1.0)


# --- search spaces --------------------------------------------------------------------------


@pytest.mark.parametrize("task", TASKS)
def test_default_spaces_have_121_points(task):
    space = load_space(default_space_path(task), task=task)
    assert space.grid_size == 121
    assert len(space.axes) == 2
    for axis in space.axes:
        axis.bounds()  # the optimisers can use every default space too


def test_space_components_and_apply():
    space = parse_space(
        {"weights": {"in_hand_xy": {"values": [1, 2]}, "linear_velocity_z": {"low": -100, "high": 0}}},
        RollingTask.default_cost,
    )
    cost = space.apply({"in_hand_xy": 7.0, "linear_velocity_z": -50.0}, RollingTask.default_cost)
    assert cost.weights.in_hand == (7.0, 7.0, 1000.0)
    assert cost.weights.linear_velocity == (10.0, 10.0, -50.0)
    assert cost.weights.orientation == RollingTask.default_cost.weights.orientation
    assert cost.norms == RollingTask.default_cost.norms
    assert space.grid_size == 0  # linear_velocity_z has no values: optimisers only
    with pytest.raises(ConfigError, match="no grid values"):
        space.grid()


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("[weights.spin]\nvalues = [1]\n", "unknown weight 'spin'"),
        ("[weights.orientation]\nvalues = []\n", "empty grid"),
        ("[weights.orientation]\nlow = -1\nhigh = 10\nscale = 'log'\n", "log-scale axis needs bounds > 0"),
        ("[weights.orientation]\nvalues = [0, 1]\nscale = 'log'\n", "log-scale axis needs bounds > 0"),
        ("[weights.orientation]\nlow = 10\nhigh = 1\n", "low must be < high"),
        ("[weights.orientation]\nvalues = [-5, 1]\n", "not a valid weight"),
        ("[weights.orientation]\nvalues = [1, 1]\n", "repeated values"),
        ("[weights.orientation]\nvalues = [1]\nsteps = 3\n", "unknown key(s) steps"),
        ("[weights.in_hand]\nvalues = [1]\n[weights.in_hand_y]\nvalues = [2]\n", "both set in_hand"),
        ("[weights.in_hand_yx]\nvalues = [1]\n", "unknown weight"),
        ("task = 'flipping'\n[weights.orientation]\nvalues = [1]\n", "not 'rolling'"),
        ("weights = 3\n", "weights: must be tables of axes"),
        ("description = 'weights and planner axes missing'\n", "nothing to vary"),
        ("[weights.orientation]\nvalues = [1\n", "not valid TOML"),
    ],
)
def test_bad_space_files(tmp_path, capsys, text, fragment):
    path = write_space(tmp_path / "space.toml", text)
    with pytest.raises(ConfigError, match=None) as info:
        load_space(path, RollingTask.default_cost, task="rolling")
    assert fragment in str(info.value)
    assert main(["search", "rolling", "--space", str(path), "--out", str(tmp_path / "out")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert fragment in line and str(path) in line
    assert not (tmp_path / "out").exists()  # nothing was started


def test_cli_user_errors(tmp_path, capsys):
    assert main(["search", "juggling"]) == 2
    assert "unknown task 'juggling'" in one_error_line(capsys.readouterr().err)
    assert main(["search", "rolling", "--space", str(tmp_path / "missing.toml")]) == 2
    assert "not found" in one_error_line(capsys.readouterr().err)
    assert main(["search", "rolling", "--task-option", "speed=2", "--out", str(tmp_path / "o0")]) == 2
    assert "does not take option(s) speed" in one_error_line(capsys.readouterr().err)
    assert main(["search", "rolling", "--strategy", "annealing"]) == 2
    assert "invalid choice" in one_error_line(capsys.readouterr().err)
    space = write_space(tmp_path / "s.toml", SMALL_GRID)
    assert main(["search", "rolling", "--space", str(space), "--budget", "7", "--out", str(tmp_path / "o")]) == 2
    assert "more than the grid's 6" in one_error_line(capsys.readouterr().err)
    grid_only = write_space(tmp_path / "g.toml", "[weights.orientation]\nvalues = [3]\n")
    argv = ["search", "rolling", "--space", str(grid_only), "--strategy", "tpe", "--out", str(tmp_path / "o2")]
    assert main(argv) == 2
    assert "no range for an optimiser" in one_error_line(capsys.readouterr().err)


# --- the search loop (fake evaluations: logic only) -----------------------------------------


def settings(tmp_path: Path, **kw) -> SearchSettings:
    space = parse_space(__import__("tomllib").loads(SMALL_GRID), RollingTask.default_cost)
    defaults = {"task": "rolling", "space": space, "duration": 0.5, "workers": 2, "out": tmp_path / "out"}
    return SearchSettings(**{**defaults, **kw})


def test_grid_finds_the_best_and_writes_outputs(tmp_path):
    summary = run_search(settings(tmp_path), fn=fake_eval)
    assert summary["complete"] == 6 and summary["failed"] == 0
    assert summary["best"]["params"] == {"orientation": 20.0, "hold_ball": 10.0}
    out = tmp_path / "out"
    rows = list(csv.DictReader((out / "ranked.csv").open()))
    study = optuna.load_study(study_name="rolling-grid", storage=f"sqlite:///{out / 'search.db'}")
    assert len(rows) == len(finished_trials(study)) == 6
    assert rows[0]["orientation"] == "20" and rows[0]["hold_ball"] == "10" and rows[0]["rank"] == "1"
    assert {"trial", "orientation", "hold_ball", "rotational_velocity_rad_s", "drops_per_minute", "score"} <= set(
        rows[0]
    )
    cost = load_cost_config(out / "best_weights.toml", RollingTask.default_cost)
    assert cost.weights.orientation == 20.0 and cost.weights.hold_ball == 10.0
    # terms outside the space keep the searched axis's defaults (rolling's default axis, -y)
    assert cost.weights.in_hand == RollingTask.defaults_for()[0].weights.in_hand
    assert main(["run", "rolling", "--weights", str(out / "best_weights.toml"), "--duration", "0.2"]) == 0
    for name in ("ranked.md", "heatmap.png", "scores.png", "search.json"):
        assert (out / name).stat().st_size > 0
    # the same search again runs nothing; a different duration is refused
    assert run_search(settings(tmp_path), fn=fake_eval)["ran_now"] == 0
    with pytest.raises(ConfigError, match="duration_s"):
        run_search(settings(tmp_path, duration=1.0), fn=fake_eval)


UNWRITABLE_FOLDER = Path("/sys/kernel")  # an existing folder that refuses new files, even to root


@pytest.mark.skipif(not UNWRITABLE_FOLDER.is_dir(), reason="needs /sys/kernel (Linux)")
def test_an_unwritable_out_folder_fails_before_the_search_starts(tmp_path):
    db = tmp_path / "elsewhere.db"  # a writable storage: only the outputs' folder is bad
    with pytest.raises(ConfigError, match="is not writable"):
        run_search(settings(tmp_path, out=UNWRITABLE_FOLDER, storage=f"sqlite:///{db}"), fn=fake_eval)
    assert not db.exists()  # no study was created, nothing evaluated


@pytest.mark.skipif(not UNWRITABLE_FOLDER.is_dir(), reason="needs /sys/kernel (Linux)")
def test_cli_unwritable_out_is_one_line_with_exit_2(tmp_path, capsys):
    space = write_space(tmp_path / "s.toml", SMALL_GRID)
    argv = ["search", "rolling", "--space", str(space), "--out", str(UNWRITABLE_FOLDER)]
    assert main([*argv, "--storage", f"sqlite:///{tmp_path / 'elsewhere.db'}"]) == 2
    assert "cannot write the search outputs in /sys/kernel" in one_error_line(capsys.readouterr().err)


def test_search_outputs_leave_no_temporary_files(tmp_path):
    run_search(settings(tmp_path), fn=fake_eval)
    names = {p.name for p in (tmp_path / "out").iterdir()}
    outputs = {"ranked.csv", "ranked.md", "best_weights.toml", "scores.png", "heatmap.png"}
    assert names == {"search.db", "search.json", *outputs}


def test_one_driver_per_study(tmp_path):
    import socket

    run_search(settings(tmp_path, budget=1), fn=fake_eval)
    study = optuna.load_study(study_name="rolling-grid", storage=f"sqlite:///{tmp_path / 'out' / 'search.db'}")
    alive = {"host": socket.gethostname(), "pid": os.getppid(), "beat": time.time()}  # a live process
    study.set_user_attr("dexmpc_driver", alive)
    with pytest.raises(ConfigError, match=f"being searched by pid {os.getppid()}"):
        run_search(settings(tmp_path, budget=2), fn=fake_eval)
    study.set_user_attr("dexmpc_driver", {**alive, "pid": 2**22 + 12345})  # a dead one: taken over
    assert run_search(settings(tmp_path, budget=2), fn=fake_eval)["complete"] == 2


@pytest.mark.parametrize("strategy", ["tpe", "cmaes"])
def test_optimisers_run_to_budget_and_resume(tmp_path, strategy):
    first = run_search(settings(tmp_path, strategy=strategy, budget=4), fn=fake_eval)
    assert first["complete"] == 4
    more = run_search(settings(tmp_path, strategy=strategy, budget=7), fn=fake_eval)
    assert more["ran_now"] == 3 and more["complete"] == 7
    study = optuna.load_study(study_name=f"rolling-{strategy}", storage=f"sqlite:///{tmp_path / 'out' / 'search.db'}")
    for t in study.trials:
        assert 1 <= t.params["orientation"] <= 100 and 1 <= t.params["hold_ball"] <= 10
    assert (tmp_path / "out" / "scores.png").exists() and not (tmp_path / "out" / "heatmap.png").exists()


def test_crashes_failures_and_timeouts_are_recorded(tmp_path):
    summary = run_search(settings(tmp_path, workers=1), fn=crash_on_80)
    assert summary["complete"] == 4 and summary["failed"] == 2  # the search went on
    study = optuna.load_study(study_name="rolling-grid", storage=f"sqlite:///{tmp_path / 'out' / 'search.db'}")
    failed = [t for t in study.trials if t.state.name == "FAIL"]
    assert {t.params["orientation"] for t in failed} == {80.0}
    assert all("worker process crashed (exit code 7)" in t.user_attrs["fail_reason"] for t in failed)
    rows = list(csv.DictReader((tmp_path / "out" / "ranked.csv").open()))
    assert [r["state"] for r in rows].count("FAIL") == 2 and "crashed" in rows[-1]["fail_reason"]

    summary = run_search(settings(tmp_path / "b", workers=2), fn=raise_on_5)
    study = optuna.load_study(study_name="rolling-grid", storage=f"sqlite:///{tmp_path / 'b' / 'out' / 'search.db'}")
    reasons = [t.user_attrs["fail_reason"] for t in study.trials if t.state.name == "FAIL"]
    assert len(reasons) == 2 and all(r.startswith("RuntimeError: simulated failure") for r in reasons)
    # --retry-failed runs the failed weights again (they fail again here), nothing else
    again = run_search(settings(tmp_path / "b", workers=2, retry_failed=True), fn=raise_on_5)
    assert again["ran_now"] == 2 and again["complete"] == 4

    executor = LocalExecutor(sleep_forever, workers=1, timeout=1.0)
    try:
        executor.submit(0, {})
        outcomes = []
        deadline = time.monotonic() + 20
        while not outcomes and time.monotonic() < deadline:
            outcomes = executor.poll(0.5)
        assert outcomes and not outcomes[0].ok and "timed out after 1 s" in outcomes[0].error
    finally:
        executor.shutdown()


# --- kill -9 mid-way and resume (real simulations, through the CLI) -------------------------


def _complete_count(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        with sqlite3.connect(db, timeout=5) as conn:
            return conn.execute("SELECT count(*) FROM trials WHERE state = 'COMPLETE'").fetchone()[0]
    except sqlite3.OperationalError:  # the schema is not there yet
        return 0


def test_kill_9_then_resume_runs_only_unfinished(tmp_path):
    space = write_space(tmp_path / "space.toml", SMALL_GRID)
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "dexmpc", "search", "rolling", "--space", str(space), "--out", str(out)]
    argv += ["--duration", "0.5", "--workers", "1"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    db = out / "search.db"
    deadline = time.monotonic() + 90
    while _complete_count(db) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    done_at_kill = _complete_count(db)
    assert 2 <= done_at_kill < 6, proc.stderr.read()

    rerun = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    assert f"resuming ({done_at_kill} finished" in rerun.stderr
    study = optuna.load_study(study_name="rolling-grid", storage=f"sqlite:///{db}")
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    per_point = Counter((t.params["orientation"], t.params["hold_ball"]) for t in complete)
    assert len(complete) == 6 and len(per_point) == 6 and set(per_point.values()) == {1}  # none repeated
    # the second run evaluated exactly the points the first had not finished
    summary = __import__("json").loads((out / "search.json").read_text())
    assert summary["ran_now"] == 6 - done_at_kill and summary["finished_before"] == done_at_kill
    interrupted = [t for t in study.trials if t.user_attrs.get("interrupted")]
    assert len(interrupted) <= 1  # at most the one evaluation that was running (1 worker)
    assert all(t.state.name == "FAIL" and "interrupted" in t.user_attrs["fail_reason"] for t in interrupted)


# --- Ray ------------------------------------------------------------------------------------


def test_search_through_a_local_ray_runtime(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        configure_logging=False,
        runtime_env={"env_vars": {"PYTHONPATH": str(REPO), "MUJOCO_GL": "egl"}},
    )
    try:
        space = parse_space({"weights": {"orientation": {"values": [5, 20, 80]}}}, RollingTask.default_cost)
        summary = run_search(settings(tmp_path, space=space, ray="auto", duration=0.2, workers=None))
        assert summary["complete"] == 3 and summary["failed"] == 0
        assert summary["executor"] == "Ray cluster (2 CPUs, 2 evaluations at a time)"
        rows = list(csv.DictReader((tmp_path / "out" / "ranked.csv").open()))
        assert len(rows) == 3 and all(r["state"] == "COMPLETE" and r["score"] for r in rows)
        assert all(float(r["duration_s"]) == 0.2 and float(r["cpu_s"]) > 0 for r in rows)  # real simulations
    finally:
        ray.shutdown()
