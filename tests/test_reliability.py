"""Reliability: no hang, no lost result, no traceback, an honest exit code (0 ok, 1 a failed run,
2 bad input, 130 Ctrl-C, 143 SIGTERM)."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT, one_error_line
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dexmpc.cli import eval_cmd
from dexmpc.cli.main import UsageError, _run_task_options, build_parser, main
from dexmpc.cli.planner_args import planner_overrides
from dexmpc.cost.weights import TERM_NAMES, ConfigError, CostConfig, load_cost_config
from dexmpc.models.official import OFFICIAL_ACTUATORS
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.runtime.closed_loop import ClosedLoop
from dexmpc.runtime.episode import planner_settings
from dexmpc.runtime.outputs import atomic_target, save_figure_atomic, write_json
from dexmpc.tasks.base import TaskError
from dexmpc.tasks.rolling import RollingTask

TINY = ["--duration", "0.1", "--samples", "4", "--horizon", "5"]
ENV = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "MUJOCO_GL": "egl"}


def hand_mjcf(path: Path, kp: float = 1e12, actuators: dict | None = None) -> Path:
    """A stand-in for the official P0 MJCF: a "root" palm with 11 feather-light hinged fingers
    under the official actuator names. The default gain is far too stiff for the timestep, so
    MuJoCo meets huge accelerations and resets the simulation."""
    names = list(OFFICIAL_ACTUATORS if actuators is None else actuators)
    fingers = "".join(
        f'<body pos="{0.01 * i} 0.05 0.02"><joint name="j{i}" axis="1 0 0" range="-1 1"/>'
        f'<geom type="capsule" size="0.005 0.01" mass="0.0001"/></body>'
        for i in range(len(names))
    )
    acts = "".join(f'<position name="{n}" joint="j{i}" kp="{kp}" ctrlrange="-1 1"/>' for i, n in enumerate(names))
    path.write_text(
        f'<mujoco><worldbody><body name="root"><geom type="box" size="0.1 0.1 0.01"/>{fingers}</body>'
        f"</worldbody><actuator>{acts}</actuator></mujoco>"
    )
    return path


# --- 1. an unstable plant -------------------------------------------------------------------------


def test_an_unstable_plant_ends_with_one_error_line_and_exit_1(tmp_path):
    model = hand_mjcf(tmp_path / "unstable.xml")
    run = subprocess.run(
        [sys.executable, "-m", "dexmpc", "run", "rolling", "--model-path", str(model), *TINY[2:], "--duration", "2"],
        capture_output=True,
        text=True,
        timeout=180,  # it used to hang forever
        env=ENV,
        cwd=tmp_path,
    )
    assert run.returncode == 1, run.stderr
    last = run.stderr.strip().splitlines()[-1]  # MuJoCo prints its own WARNING lines before
    assert last.startswith("dexmpc: error: the plant's simulation went unstable"), run.stderr
    assert "Traceback" not in run.stderr


@pytest.fixture(scope="module")
def scene():
    return build_scene(SceneOptions())


def test_one_divergence_is_counted_and_the_episode_goes_on(scene, tmp_path, monkeypatch):
    """A NaN velocity makes MuJoCo warn (bad qvel) and reset the simulation to t = 0; the loop
    notices, restarts the plant at the next control time and finishes the episode."""
    monkeypatch.chdir(tmp_path)  # MuJoCo logs its warning to ./MUJOCO_LOG.TXT
    task = RollingTask(scene)
    loop = ClosedLoop(task, task.planner_defaults.model_copy(update={"num_samples": 4, "horizon": 5}), nthread=1)

    def poison(plant, t):
        if abs(t - 0.2) < 0.02:
            plant.data.qvel[0] = np.nan

    try:
        episode = loop.run_lockstep(0.5, on_step=poison)
    finally:
        loop.close()
    assert episode.metrics["plant_divergences"] == 1
    assert len(episode.log.times) == 15  # every control step of 0.5 s ran


# --- 2. eval with failed episodes ------------------------------------------------------------------


def fail_flipping(spec):
    """A worker stand-in (module level: picklable): flipping fails, the rest succeed instantly."""
    from test_eval import fake_episode

    if spec.task == "flipping":
        raise RuntimeError("the plant exploded")
    return fake_episode(spec)


def test_eval_with_a_failed_episode_exits_1_and_keeps_the_others(tmp_path, capsys):
    out = tmp_path / "eval"
    args = build_parser().parse_args(["eval", "--tasks", "flipping,catching", "--workers", "2", "--out", str(out)])
    assert eval_cmd.run(args, episode_fn=fail_flipping) == 1
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("dexmpc: error:")]
    assert errors == ["dexmpc: error: episode flipping failed: RuntimeError: the plant exploded"]
    results = json.loads((out / "results.json").read_text())
    assert "metrics" in results["catching"] and "error" in results["flipping"]


# --- 4. an MJCF that is not the hand -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("mjcf", "fragment"),
    [
        ('<mujoco><worldbody><body name="b"><geom size="0.1"/></body></worldbody></mujoco>', "no body named 'root'"),
        ("<mujoco><worldbody/></mujoco>", "no body named 'root'"),
        (None, "has 1 actuator(s), missing thumb_base2pp"),
        ('<mujoco><worldbody><body name="root"><geom size="0.1"/></body></worldbody></mujoco>', "no actuators"),
    ],
)
def test_an_mjcf_that_is_not_the_hand_is_one_line(tmp_path, capsys, mjcf, fragment):
    path = tmp_path / "tiny.xml"
    if mjcf is None:
        hand_mjcf(path, actuators={"root2thumb_base": "thumb_cmc"})
    else:
        path.write_text(mjcf)
    assert main(["run", "rolling", "--model", "official", "--model-path", str(path), *TINY]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "is not the Faive P0 hand" in line and fragment in line


# --- 5. seeds, 7. durations -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "rolling", "--seed", "-1"],
        ["run", "rolling", "--seed", str(2**32)],
        ["search", "rolling", "--sampler-seed", "-1"],
        ["eval", "--seed", "-1"],
    ],
)
def test_bad_seeds_are_one_line(argv, capsys, tmp_path):
    assert main([*argv, "--out" if argv[0] != "run" else "--json", str(tmp_path / "o")]) == 2
    assert "a seed must be an integer from 0 to 4294967295" in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("command", [["run", "rolling"], ["eval"], ["search", "rolling"]])
def test_durations_over_24_hours_are_one_line(command, capsys):
    assert main([*command, "--duration", "86401"]) == 2
    assert "at most 86400" in one_error_line(capsys.readouterr().err)


# --- 6. outputs ----------------------------------------------------------------------------------


def test_json_path_with_a_tilde_is_expanded(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HOME", str(tmp_path))
    assert main(["run", "rolling", *TINY, "--json=~/x.json"]) == 0
    assert json.loads((tmp_path / "x.json").read_text())["interrupted"] is False
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]  # no temporary file left


@pytest.mark.parametrize(
    ("flag", "path", "fragment"),
    [
        ("--json", "/sys/x.json", "is not writable"),  # /sys refuses new files, even to root
        ("--video", "/sys/x.mp4", "is not writable"),
        ("--video", "{tmp}/x.txt", "must end in .mp4"),
        ("--json", "{tmp}/no/such/x.json", "does not exist"),
    ],
)
def test_unwritable_outputs_fail_before_the_run(tmp_path, capsys, flag, path, fragment):
    argv = ["run", "rolling", "--duration", "600", flag, path.format(tmp=tmp_path)]  # would take minutes
    assert main(argv) == 2
    assert fragment in one_error_line(capsys.readouterr().err)


def test_an_unwritable_eval_folder_fails_before_any_episode(capsys):
    assert main(["eval", "--tasks", "rolling", "--out", "/sys"]) == 2
    assert "is not writable" in one_error_line(capsys.readouterr().err)


def test_a_json_that_cannot_be_written_leaves_nothing(tmp_path):
    folder = tmp_path / "gone"
    with pytest.raises(ConfigError, match="cannot write"):
        write_json(folder / "x.json", {"a": 1})
    assert list(tmp_path.iterdir()) == []


def test_an_output_interrupted_half_way_keeps_the_previous_file_whole(tmp_path):
    path = tmp_path / "ranked.csv"
    path.write_text("previous\n")
    with pytest.raises(KeyboardInterrupt), atomic_target(path) as tmp:
        tmp.write_text("half a ta")
        raise KeyboardInterrupt
    assert path.read_text() == "previous\n" and list(tmp_path.iterdir()) == [path]


def test_a_figure_saved_atomically_is_a_png_under_its_own_name(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1, 1))
    fig.add_subplot().plot([0, 1])
    path = save_figure_atomic(fig, tmp_path / "scores.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and list(tmp_path.iterdir()) == [path]


def test_a_video_that_fails_at_the_end_leaves_no_file_and_says_why(tmp_path, scene):
    import shutil

    import mujoco

    from dexmpc.media.video import VideoRecorder

    folder = tmp_path / "v"
    folder.mkdir()
    data = mujoco.MjData(scene.model)
    mujoco.mj_forward(scene.model, data)
    recorder = VideoRecorder(scene.model, folder / "run.mp4", width=64, height=48)
    assert recorder.available, "EGL rendering unavailable (install libegl1 libegl-mesa0 ...)"
    for _ in range(3):
        recorder.capture(data)
    shutil.rmtree(folder)  # the rename to run.mp4 now fails
    assert recorder.close() is None
    assert recorder.error.startswith(f"cannot write video {folder / 'run.mp4'}")
    assert list(tmp_path.iterdir()) == []


# --- 7. weights files ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("orientation = true", "orientation: must be a number, not true/false"),
        ("in_hand = [1, false, 0]", "in_hand.1: must be a number, not true/false"),
        ('[norms.in_hand]\nname = "pseudo_huber"\nparam = 0', "needs a scale param > 0"),
        ('[norms.hold_ball]\nname = "quartic"', "needs a scale param > 0"),
    ],
)
def test_weights_booleans_and_zero_norm_scales_are_rejected(tmp_path, text, fragment):
    path = tmp_path / "w.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=fragment):
        load_cost_config(path, RollingTask.default_cost)


def test_weights_file_with_a_bom_is_read(tmp_path):
    path = tmp_path / "w.toml"
    path.write_bytes(b"\xef\xbb\xbforientation = 7\n")
    assert load_cost_config(path, RollingTask.default_cost).weights.orientation == 7.0


# --- 7. search: workers and Ray --------------------------------------------------------------------


def test_search_workers_are_capped_at_the_budget(tmp_path):
    pytest.importorskip("optuna")
    from search_fakes import fake_eval

    from dexmpc.tuning.search import SearchSettings, run_search
    from dexmpc.tuning.space import default_space_path, load_space

    space = load_space(default_space_path("rolling"), RollingTask.default_cost, task="rolling")
    seen = {}
    run_search(
        SearchSettings(task="rolling", space=space, budget=2, workers=100, out=tmp_path / "s", duration=0.1),
        fn=fake_eval,
        on_start=seen.update,
    )
    assert seen["capacity"] == 2


def test_search_with_nothing_at_the_ray_address_fails_at_once(tmp_path, capsys):
    with socket.socket() as probe:  # a loopback port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    argv = ["search", "rolling", "--ray", f"127.0.0.1:{port}", "--budget", "1", "--out", str(tmp_path / "s")]
    assert main(argv) == 2
    assert f"cannot reach the Ray cluster at 127.0.0.1:{port}" in one_error_line(capsys.readouterr().err)


# --- 7. SIGTERM ------------------------------------------------------------------------------------


def test_sigterm_writes_the_partial_json_and_a_whole_video(tmp_path):
    """SIGTERM stops a run like Ctrl-C: exit 143, the JSON of the part that ran, the video finished
    under its name (it is written to a temporary name until then)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "dexmpc", "run", "rolling", "--duration", "600", *TINY[2:], "--json", "x.json",
         "--video", "v.mp4"],
        cwd=tmp_path,
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for _ in range(600):  # until the video has frames (its temporary file appears)
            if any(p.name.endswith(".partial.mp4") for p in tmp_path.iterdir()) or proc.poll() is not None:
                break
            time.sleep(0.1)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 143, err
    assert json.loads((tmp_path / "x.json").read_text())["interrupted"] is True
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4", "x.json"]
    import imageio.v2 as imageio

    with imageio.get_reader(tmp_path / "v.mp4", format="FFMPEG") as reader:
        assert reader.count_frames() > 0


# --- fuzz: weights TOML and the CLI's numeric options -----------------------------------------------

FUZZ = settings(max_examples=300, derandomize=True, deadline=None, suppress_health_check=list(HealthCheck))


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return {math.inf: "inf", -math.inf: "-inf"}.get(value, repr(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(value)


scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**20), 10**20),
    st.booleans(),
    st.text(max_size=5),
)
values = st.one_of(scalars, st.lists(scalars, max_size=4))
keys = st.sampled_from([*TERM_NAMES, "bogus", "norms", "weights"])
norm_tables = st.dictionaries(
    st.sampled_from([*TERM_NAMES, "bogus"]),
    st.fixed_dictionaries(
        {"name": st.one_of(st.sampled_from(["quadratic", "l2", "pseudo_huber", "quartic", "nope"]), scalars)},
        optional={"param": scalars, "extra": scalars},
    ),
    max_size=3,
)


@st.composite
def weights_toml(draw) -> str:
    lines = [f"{key} = {_toml_value(draw(values))}" for key in draw(st.lists(keys, max_size=5, unique=True))]
    for term, table in draw(norm_tables).items():
        lines.append(f"[norms.{term}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in table.items())
    text = "\n".join(lines)
    if draw(st.booleans()):  # sometimes mangled: any text at all
        text = draw(st.text(max_size=30)) + text[: draw(st.integers(0, len(text)))]
    return text


@FUZZ
@given(text=weights_toml())
def test_fuzz_weights_files_load_or_give_one_line(tmp_path_factory, text):
    path = tmp_path_factory.getbasetemp() / "fuzz_weights.toml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        cost = load_cost_config(path, RollingTask.default_cost)
    except ConfigError as exc:
        assert "\n" not in str(exc)
    else:
        assert isinstance(cost, CostConfig)


NUMERIC_FLAGS = {
    "run": ["--duration", "--seed", "--throws", "--target-height", "--nthread", "--order", "--knots", "--samples",
            "--horizon", "--sigma", "--plan-iterations", "--noise-correlation"],
    "eval": ["--duration", "--seed", "--workers", "--throws"],
    "search": ["--budget", "--duration", "--seeds", "--workers", "--eval-timeout", "--sampler-seed"],
}
numbers_as_text = st.one_of(
    st.integers(-(2**40), 2**40).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", "nan", "inf", "-0", "1e400", "0x10", "1_000", "  3 ", "\u0661"]),
    st.text(max_size=6),
)


@FUZZ
@given(
    command=st.sampled_from(sorted(NUMERIC_FLAGS)),
    picks=st.lists(st.tuples(st.integers(0, 11), numbers_as_text), max_size=4),
)
def test_fuzz_numeric_options_parse_or_give_one_line(scene, command, picks):
    """Parsing plus the checks `run` makes before simulating: a valid namespace or a one-line error."""
    flags = NUMERIC_FLAGS[command]
    argv = [command] + (["rolling"] if command != "eval" else [])
    for index, value in picks:
        argv.append(f"{flags[index % len(flags)]}={value}")
    try:
        args = build_parser().parse_args(argv)
        if command == "run":
            _run_task_options(args)
            planner_settings(RollingTask.planner_defaults, planner_overrides(args), scene.model)
    except (UsageError, ConfigError, TaskError) as exc:
        assert "\n" not in str(exc) and str(exc)
