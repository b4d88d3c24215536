"""`dexmpc eval --resume`, and the results it saves after every episode (instant stand-in
episodes in spawned workers, as in test_eval)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from test_eval import ROLLING, fake_episode

from dexmpc.cli import eval_cmd
from dexmpc.cli.main import build_parser
from dexmpc.cost.weights import ConfigError
from dexmpc.runtime.eval_resume import load_series, save_series

TESTS = Path(__file__).resolve().parent


def recorded_episode(spec):
    """A worker stand-in (module level: picklable). The workers are forked from a server started
    once per test session, so it takes its orders from control.json beside the episode's weights
    file, not from the environment: leaves its episode's name in the folder "ran", fails for the
    episode "fail" names, sleeps for the one "slow" names."""
    control = json.loads((Path(spec.weights_path).parent / "control.json").read_text())
    Path(control["ran"], spec.name).touch()
    if spec.name == control.get("fail"):
        raise RuntimeError("the plant exploded")
    if spec.name == control.get("slow"):
        time.sleep(60)
    return fake_episode(spec)


class Control:
    """The stand-in's orders (control.json) and the folder it leaves the names of episodes it ran in."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.ran = folder / "ran"
        self.ran.mkdir()
        (folder / "w.toml").write_text("")  # the task's default weights
        self.set()

    def set(self, **orders: str) -> None:
        (self.folder / "control.json").write_text(json.dumps({"ran": str(self.ran), **orders}))

    def episodes_run(self) -> list[str]:
        """The episodes run since the last call."""
        names = sorted(p.name for p in self.ran.iterdir())
        for name in names:
            (self.ran / name).unlink()
        return names

    def argv(self, out: Path, *extra: str, duration: str = "0.1", workers: str = "2") -> list[str]:
        return ["eval", "--tasks", "rolling", "--duration", duration, "--workers", workers, "--out", str(out),
                "--weights", f"rolling={self.folder / 'w.toml'}", *extra]


def _eval(control: Control, out: Path, *extra: str, duration: str = "0.1") -> int:
    args = build_parser().parse_args(control.argv(out, *extra, duration=duration))
    return eval_cmd.run(args, episode_fn=recorded_episode)


@pytest.fixture
def control(tmp_path) -> Control:
    folder = tmp_path / "control"
    folder.mkdir()
    return Control(folder)


def test_resume_runs_only_the_failed_episode_and_keeps_the_others(tmp_path, control):
    out = tmp_path / "eval"
    control.set(fail="rolling_-y")
    assert _eval(control, out) == 1
    first = json.loads((out / "results.json").read_text())
    control.episodes_run()
    control.set()
    assert _eval(control, out, "--resume") == 0
    assert control.episodes_run() == ["rolling_-y"]
    results = json.loads((out / "results.json").read_text())
    assert list(results) == ROLLING and "metrics" in results["rolling_-y"]
    kept = [name for name in ROLLING if name != "rolling_-y"]
    assert {name: results[name] for name in kept} == {name: first[name] for name in kept}


def test_resume_records_which_episodes_it_kept(tmp_path, control):
    out = tmp_path / "eval"
    control.set(fail="rolling_-y")
    _eval(control, out)
    control.set()
    _eval(control, out, "--resume")
    settings = json.loads((out / "eval.json").read_text())["settings"]
    assert settings["resumed_episodes"] == sorted(name for name in ROLLING if name != "rolling_-y")


def test_without_resume_every_episode_runs_again(tmp_path, control):
    out = tmp_path / "eval"
    assert _eval(control, out) == 0
    control.episodes_run()
    assert _eval(control, out) == 0
    assert control.episodes_run() == sorted(ROLLING)


def test_resume_refuses_an_evaluation_with_other_settings_and_leaves_it(tmp_path, control):
    out = tmp_path / "eval"
    assert _eval(control, out) == 0
    before = (out / "results.json").read_bytes()
    with pytest.raises(ConfigError, match=r"other settings for rolling_\+x, .*leave out --resume"):
        _eval(control, out, "--resume", duration="0.2")
    assert (out / "results.json").read_bytes() == before


def test_resume_refuses_results_of_another_mujoco_version(tmp_path, control):
    out = tmp_path / "eval"
    assert _eval(control, out) == 0
    info = json.loads((out / "eval.json").read_text())
    info["machine"]["mujoco"] = "0.0.1"
    (out / "eval.json").write_text(json.dumps(info))
    with pytest.raises(ConfigError, match=r"ran on MuJoCo 0\.0\.1"):
        _eval(control, out, "--resume")


def test_plot_data_saved_for_an_episode_reads_back_the_same(tmp_path):
    series = {
        "times": np.arange(4) / 30.0,
        "drop_times": [0.05],
        "terms": {"in_hand": np.ones(4), "orientation": np.arange(4.0)},
        "ball_height": np.full(4, 0.02),
        "target_height": 0.1,
        "axis": "+x",
        "desired_speed": None,
    }
    save_series(tmp_path, "flipping@s1", series)
    back = load_series(tmp_path, "flipping@s1")
    assert back is not None and set(back) == set(series)
    assert back["drop_times"] == [0.05] and back["target_height"] == 0.1
    assert back["axis"] == "+x" and back["desired_speed"] is None
    assert all(np.array_equal(back["terms"][k], v) for k, v in series["terms"].items())
    assert np.array_equal(back["times"], series["times"]) and np.array_equal(back["ball_height"], series["ball_height"])


KILLED_EVAL = """
import sys
sys.path.insert(0, {tests!r})
from test_eval_resume import recorded_episode
from dexmpc.cli import eval_cmd
from dexmpc.cli.main import build_parser
eval_cmd.run(build_parser().parse_args({argv!r}), episode_fn=recorded_episode)
"""


def test_a_killed_evaluation_keeps_what_it_finished_and_resumes_from_there(tmp_path, control):
    """SIGKILL (no chance to write anything at the end) after the first episode: its result and plot
    data are on disk, and --resume runs only the other five."""
    out = tmp_path / "eval"
    control.set(slow="rolling_-x")  # the second episode, with one worker
    script = textwrap.dedent(KILLED_EVAL).format(tests=str(TESTS), argv=control.argv(out, workers="1"))
    proc = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and not (control.ran / "rolling_-x").exists():
            time.sleep(0.05)  # until the first episode is done (and saved) and the second runs
        time.sleep(0.5)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    assert list(json.loads((out / "results.json").read_text())) == ["rolling_+x"]
    control.episodes_run()
    control.set()
    assert _eval(control, out, "--resume") == 0
    assert control.episodes_run() == sorted(set(ROLLING) - {"rolling_+x"})
    assert (out / "cost_terms_rolling_+x.png").is_file()  # its plot, from the saved plot data
