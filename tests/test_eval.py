"""`dexmpc eval`: the outputs of a tiny real run, user errors, and (with instant stand-in episodes)
a failing episode, a crashing worker and Ctrl-C."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time

import numpy as np
import pytest
from conftest import one_error_line

from dexmpc.cli.main import main
from dexmpc.runtime.evaluate import (
    EpisodeSpec,
    parse_weights,
    plan_episodes,
    plan_seeded_episodes,
    run_episodes,
    write_outputs,
)
from dexmpc.tasks.flipping import FlippingTask

ROLLING = [f"rolling_{a}" for a in ("+x", "-x", "+y", "-y", "+z", "-z")]
RUN_KEYS = {"task", "metrics", "config", "timing", "video", "simulated_s", "interrupted", "environment"}


# --- stand-ins for run_episode, run in spawned workers (module level: picklable) ----------------


def fake_episode(spec: EpisodeSpec) -> dict:
    """No simulation: "fail*" raises, "crash*" kills its worker, "slow*" sleeps; others succeed."""
    if spec.name.startswith("fail"):
        raise ValueError(f"bad episode {spec.name}")
    if spec.name.startswith("crash"):
        os._exit(7)
    if spec.name.startswith("slow"):
        time.sleep(60)
    times = np.arange(3) / 30.0
    result = {
        "task": spec.task,
        "metrics": {
            "rotational_velocity_rad_s": 1.0 + spec.seed,
            "drops_per_minute": 0.0,
            "drops": 0.0,
            "duration_s": 0.1,
        },
        "config": {"task": spec.task, "task_options": {"axis": spec.axis}},
        "timing": {"wall_time_s": 0.01, "realtime_factor": 10.0, "median_plan_ms": 1.0, "planner_iterations": 3},
        "video": None,
        "simulated_s": 0.1,
        "interrupted": False,
    }
    series = {"times": times, "drop_times": [], "terms": {"in_hand": np.ones(3)}, "rotation_angle": times}
    return {"result": result, "series": series}


# --- the real thing, tiny ---------------------------------------------------------------------


def test_eval_writes_results_markdown_and_plots(tmp_path, capsys):
    out = tmp_path / "tmp"
    argv = ["eval", "--tasks", "rolling,flipping", "--duration", "0.3", "--workers", "2", "--out", str(out)]
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert list(results) == [*ROLLING, "flipping"]
    for name, entry in results.items():
        assert set(entry) == RUN_KEYS, name  # exactly what `dexmpc run --json` writes
        assert entry["config"]["duration_s"] == pytest.approx(0.3)
        iterations = entry["config"]["planner"]["iterations"]
        assert entry["timing"]["planner_iterations"] == 9 * iterations
    assert results["rolling_-x"]["config"]["planner"]["iterations"] == 4  # rolling's per-axis defaults
    # flipping's defaults (shared noise, 3 iterations, 0.5-s horizon) are what the eval planned with
    assert results["flipping"]["config"]["planner"] == FlippingTask.planner_defaults.model_dump()
    assert results["rolling_-z"]["config"]["task_options"]["axis"] == "-z"
    assert "rotational_velocity_rad_s" in results["rolling_+x"]["metrics"]
    assert {"flip_height_m", "flips_per_minute", "drops_per_minute"} <= set(results["flipping"]["metrics"])

    md = (out / "results.md").read_text()
    assert "Paper sim (optimal weights)" in md and "Paper sim (evol. weights)" in md and "Paper real" in md
    assert "9.6 cm, 48 flips/min, 1 drop/min" in md and "14 cm, 91 flips/min, 33 drops/min" in md
    assert "1 rad/s, no drops" in md and "0.35 rad/s, occasional drops" in md
    assert "1.01 rad/s, no drops" in md  # per-axis (+z) from the paper's text
    assert "11.4 cm, 100 flips/min, no drops" in md and "67 % (24/36)" in md
    assert "Real-time factor" in md
    assert "| rolling_-x | ok | 0.3 |" in md and md.split("| rolling_-x | ok |")[1].split("\n")[0].endswith("| 4 |")

    for png in ["ball_height_flipping.png", "rotation_rolling.png", *[f"cost_terms_{n}.png" for n in results]]:
        assert (out / png).stat().st_size > 1000, png
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    info = json.loads((out / "eval.json").read_text())
    assert {"cpu_count", "processor", "load_average", "load_average_end"} <= set(info["machine"])
    assert info["episodes"]["flipping"]["realtime_factor"] > 0
    assert info["interrupted"] is False and info["settings"]["workers"] == 2
    assert "flipping" in capsys.readouterr().out


def test_eval_plans_every_episode_on_the_calibrated_model(tmp_path):
    params = tmp_path / "params.toml"
    params.write_text("[hand]\npalm_z_offset = 0.005\n")
    out = tmp_path / "out"
    argv = ["eval", "--tasks", "rolling", "--duration", "0.1", "--workers", "1", "--hand-params", str(params)]
    assert main([*argv, "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    palms = {name: entry["config"]["hand_params"]["hand"]["palm_z_offset"] for name, entry in results.items()}
    assert palms == dict.fromkeys(ROLLING, 0.005)


def test_eval_in_real_time_plans_every_episode_on_the_wall_clock(tmp_path):
    out = tmp_path / "out"
    argv = ["eval", "--tasks", "flipping", "--seeds", "1,2", "--duration", "0.3", "--realtime", "--out", str(out)]
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert {name: entry["config"]["mode"] for name, entry in results.items()} == dict.fromkeys(
        ["flipping@s1", "flipping@s2"], "realtime"
    )


# --- user errors ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["eval", "--tasks", "rolling,juggling"], "unknown task 'juggling'"),
        (["eval", "--tasks", " , "], "no task"),
        (["eval", "--tasks", "rolling", "--weights", "flipping=w.toml"], "not evaluated"),
        (["eval", "--tasks", "rolling", "--weights", "rolling"], "TASK=FILE"),
        (["eval", "--tasks", "rolling", "--weights", "rolling=/no/such/w.toml"], "not found"),
        (["eval", "--duration", "0"], "--duration"),
        (["eval", "--workers", "0"], "--workers"),
        (["eval", "--throws", "x"], "--throws"),
        (["eval", "--tasks", "rolling", "--hand-params", "/no/such/params.toml"], "params.toml"),
        (["eval", "--tasks", "flipping", "--realtime", "--workers", "2"], "--workers"),
    ],
)
def test_eval_user_errors(argv, fragment, capsys, tmp_path):
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    assert fragment in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "out" / "results.json").exists()


def test_eval_out_must_not_be_a_file(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("")
    assert main(["eval", "--tasks", "rolling", "--out", str(target)]) == 2
    assert "is a file" in one_error_line(capsys.readouterr().err)


def test_plan_episodes(tmp_path):
    weights = tmp_path / "w.toml"
    weights.write_text("orientation = 5.0\n")
    specs = plan_episodes(
        ["rolling", "catching", "flipping_arm"], duration=None, seed=4, weights={"rolling": str(weights)}, throws=7
    )
    names = [s.name for s in specs]
    assert names == [*ROLLING, "catching", "flipping_arm"]
    by_name = {s.name: s for s in specs}
    assert all(by_name[n].duration == 600.0 and by_name[n].weights_path == str(weights.resolve()) for n in ROLLING)
    assert by_name["catching"].duration is None  # until all throws are done
    assert by_name["catching"].task_options == {"throws": 7} and by_name["catching"].weights_path is None
    assert by_name["flipping_arm"].duration == 600.0 and all(s.seed == 4 for s in specs)
    assert plan_episodes(["catching"], duration=5.0)[0].duration == 5.0
    assert parse_weights(["rolling = a.toml", "flipping=b.toml"]) == {"rolling": "a.toml", "flipping": "b.toml"}


# --- failures, crashes and Ctrl-C (stand-in episodes) -----------------------------------------


def wait_for_no_children(timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while mp.active_children() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not mp.active_children()


def test_failing_and_crashing_episodes_do_not_stop_the_others(tmp_path):
    specs = [
        EpisodeSpec("ok_a", "rolling", 0.1, axis="+x"),
        EpisodeSpec("fail_b", "rolling", 0.1),
        EpisodeSpec("crash_c", "rolling", 0.1),
        EpisodeSpec("ok_d", "rolling", 0.1, axis="-x"),
    ]
    seen: list[str] = []
    outcome = run_episodes(specs, workers=2, on_done=lambda name, *_: seen.append(name), episode_fn=fake_episode)
    assert not outcome.interrupted
    assert sorted(seen) == sorted(s.name for s in specs)
    assert outcome.results["ok_a"]["metrics"]["rotational_velocity_rad_s"] == 1.0
    assert outcome.results["ok_d"]["metrics"]["rotational_velocity_rad_s"] == 1.0
    assert "ValueError: bad episode fail_b" in outcome.results["fail_b"]["error"]
    assert "worker process died" in outcome.results["crash_c"]["error"]
    assert set(outcome.failed()) == {"fail_b", "crash_c"}

    paths = write_outputs(tmp_path, outcome, {"duration_text": "0.1 s", "seed": 0, "weights": {}, "workers": 2}, {})
    results = json.loads(paths["results.json"].read_text())
    assert list(results) == ["ok_a", "fail_b", "crash_c", "ok_d"]
    assert results["fail_b"] == {"task": "rolling", "episode": "fail_b", "error": outcome.results["fail_b"]["error"]}
    assert "failed: ValueError" in paths["results.md"].read_text()
    wait_for_no_children()


def test_ctrl_c_keeps_the_finished_episodes(tmp_path):
    specs = [
        EpisodeSpec("ok_a", "rolling", 0.1, axis="+x"),
        EpisodeSpec("slow_b", "rolling", 0.1),
        EpisodeSpec("ok_c", "rolling", 0.1, axis="+y"),
    ]

    def on_done(name: str, entry: dict, finished: int, total: int) -> None:
        if name == "ok_a":
            raise KeyboardInterrupt  # as Ctrl-C would, while slow_b runs

    start = time.monotonic()
    outcome = run_episodes(specs, workers=2, on_done=on_done, episode_fn=fake_episode)
    assert time.monotonic() - start < 30  # slow_b (60 s) was stopped, not waited for
    assert outcome.interrupted
    assert list(outcome.results) == ["ok_a"]
    assert outcome.not_finished == ["slow_b", "ok_c"]
    wait_for_no_children()

    paths = write_outputs(tmp_path, outcome, {"duration_text": "0.1 s", "seed": 0, "weights": {}, "workers": 2}, {})
    assert list(json.loads(paths["results.json"].read_text())) == ["ok_a"]
    info = json.loads(paths["eval.json"].read_text())
    assert info["interrupted"] is True and info["episodes"]["slow_b"]["status"] == "not finished"
    assert (tmp_path / "rotation_rolling.png").is_file() and (tmp_path / "cost_terms_ok_a.png").is_file()
    assert "not finished" in paths["results.md"].read_text()


# --- several seeds ----------------------------------------------------------------------------


def test_eval_over_two_seeds_names_and_summarizes_each_seed(tmp_path):
    out = tmp_path / "out"
    assert main(["eval", "--tasks", "flipping", "--duration", "0.2", "--seeds", "0-1", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert {name: entry["config"]["seed"] for name, entry in results.items()} == {"flipping@s0": 0, "flipping@s1": 1}
    summary = json.loads((out / "summary.json").read_text())
    flips = summary["episodes"]["flipping"]["metrics"]["flips_per_minute"]
    assert flips["n"] == 2 and flips["values"] == {
        "0": results["flipping@s0"]["metrics"]["flips_per_minute"],
        "1": results["flipping@s1"]["metrics"]["flips_per_minute"],
    }


def test_one_seed_plans_exactly_the_single_seed_episodes():
    assert plan_seeded_episodes(["rolling", "flipping"], [3], duration=1.0) == plan_episodes(
        ["rolling", "flipping"], duration=1.0, seed=3
    )


def test_several_seeds_plan_each_episode_once_per_seed():
    specs = plan_seeded_episodes(["flipping", "catching"], [0, 2], duration=1.0)
    assert [(s.name, s.seed) for s in specs] == [
        ("flipping@s0", 0),
        ("flipping@s2", 2),
        ("catching@s0", 0),
        ("catching@s2", 2),
    ]


def test_seed_summary_and_its_results_section(tmp_path):
    specs = plan_seeded_episodes(["rolling"], [0, 1, 2], duration=0.1)
    outcome = run_episodes(specs, workers=2, episode_fn=fake_episode)  # omega = 1 + seed
    settings = {"duration_text": "0.1 s", "seed": 0, "seeds": [0, 1, 2], "weights": {}, "workers": 2}
    paths = write_outputs(tmp_path, outcome, settings, {})
    summary = json.loads(paths["summary.json"].read_text())["episodes"]
    omega = summary["rolling_+x"]["metrics"]["rotational_velocity_rad_s"]
    assert (omega["mean"], omega["n"], omega["values"]) == (2.0, 3, {"0": 1.0, "1": 2.0, "2": 3.0})
    # t(0.975, 2) = 4.3027 times the standard error 1 / sqrt(3)
    assert (omega["ci95_low"], omega["ci95_high"]) == pytest.approx((2.0 - 2.48414, 2.0 + 2.48414), abs=1e-4)
    md = paths["results.md"].read_text()
    assert "| rolling_+x | rotational_velocity_rad_s | 2 | -0.4841 | 4.484 | 3 | 0.96 rad/s, no drops |" in md
    wait_for_no_children()


@pytest.mark.parametrize("seeds", ["-1", "1.5", "2-1", "a", "0,,1"])
def test_eval_rejects_bad_seeds(seeds, capsys, tmp_path):
    assert main(["eval", "--seeds", seeds, "--out", str(tmp_path / "out")]) == 2
    assert "--seeds" in one_error_line(capsys.readouterr().err)
