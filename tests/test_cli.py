"""The `dexmpc` command line: results, argument parsing, one-line errors with exit code 2, Ctrl-C."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import one_error_line

from dexmpc.cli.main import UsageError, _join_dashed_values, build_parser, main
from dexmpc.cli.planner_args import PLANNER_FLAGS, SWITCH_FLAGS, TEXT_FLAGS
from dexmpc.cost.weights import ConfigError
from dexmpc.models.scene import build_scene
from dexmpc.planners.registry import field_limits, parameter_field
from dexmpc.runtime.closed_loop import ClosedLoop
from dexmpc.runtime.episode import run_task
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.base import TaskError
from dexmpc.tasks.registry import TASKS, make_task
from dexmpc.tasks.rolling import RollingTask

REPO = Path(__file__).resolve().parents[1]
RESULT_KEYS = {"task", "metrics", "config", "timing"}
CONFIG_KEYS = {"task", "task_options", "planner", "cost", "scene", "seed", "duration_s", "mode"}
TIMING_KEYS = {"wall_time_s", "realtime_factor", "median_plan_ms", "planner_iterations"}


def run_cli(subprocess_argv: list[str], env: dict | None = None, **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), **(env or {})}
    code = "from dexmpc.cli.main import main; raise SystemExit(main())"
    return subprocess.run(
        [sys.executable, "-c", code, *subprocess_argv],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        **kwargs,
    )


# --- results --------------------------------------------------------------------------------


def test_run_writes_json(tmp_path, capsys):
    out = tmp_path / "out.json"
    assert main(["run", "rolling", "--axis", "-y", "--duration", "1", "--seed", "3", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert RESULT_KEYS <= set(result)
    assert CONFIG_KEYS <= set(result["config"])
    assert TIMING_KEYS <= set(result["timing"])
    assert set(result["config"]["scene"]) >= {"hand", "tilt_deg", "timestep", "ball_radius"}
    assert result["task"] == "rolling"
    assert result["config"]["task_options"]["axis"] == "-y"
    assert result["config"]["mode"] == "lockstep"
    assert result["config"]["seed"] == 3
    assert result["config"]["duration_s"] == 1.0
    assert result["config"]["cost"]["weights"]["in_hand"] == list(
        RollingTask.defaults_for(axis="-y")[0].weights.in_hand
    )
    assert result["config"]["planner"]["num_samples"] == RollingTask.planner_defaults.num_samples
    # 30 control steps, each with -y's default 2 planner iterations
    assert result["config"]["planner"]["iterations"] == RollingTask.defaults_for(axis="-y")[1].iterations == 2
    assert result["timing"]["planner_iterations"] == 30 * 2
    assert result["metrics"]["duration_s"] == 1.0
    assert "rotational_velocity_rad_s" in capsys.readouterr().out


def test_run_task_returns_log_and_plain_json():
    result, log = run_task(RunSpec("rolling", axis="+x", duration=0.3, seed=0))
    json.dumps(result, allow_nan=False)  # plain types only
    assert len(log.times) == 9 and len(log.sensordata) == 9
    assert result["config"]["task_options"]["axis"] == "+x"


def test_weights_file_applies(tmp_path):
    weights = tmp_path / "w.toml"
    weights.write_text("orientation = 5.0\nin_hand = [1, 2, 3]\n")
    out = tmp_path / "out.json"
    assert main(["run", "rolling", "--duration", "0.2", "--weights", str(weights), "--json", str(out)]) == 0
    cost = json.loads(out.read_text())["config"]["cost"]["weights"]
    assert cost["orientation"] == 5.0 and cost["in_hand"] == [1.0, 2.0, 3.0]
    assert cost["hold_ball"] == RollingTask.defaults_for(axis="-y")[0].weights.hold_ball  # untouched default


def warning_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("dexmpc: warning: ")]


def test_viewer_without_display_warns_and_the_run_goes_on(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "run.json"
    assert main(["run", "rolling", "--duration", "0.3", "--viewer", "--json", str(out)]) == 0
    err = capsys.readouterr().err
    assert any("viewer disabled: no display" in line for line in warning_lines(err)), err
    assert out.is_file()


def test_video_is_written_without_a_display(tmp_path, monkeypatch, capsys, offscreen_rendering):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    video = tmp_path / "run.mp4"
    assert main(["run", "rolling", "--duration", "0.3", "--video", str(video)]) == 0
    assert video.stat().st_size > 0, capsys.readouterr().err


def test_video_without_opengl_warns_and_the_run_goes_on(tmp_path):
    # A real failure: EGL loads, but libglvnd finds no vendor driver (as in test_video).
    no_gl = {"MUJOCO_GL": "egl", "__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "no_such_vendor.json")}
    video, out = tmp_path / "run.mp4", tmp_path / "run.json"
    done = run_cli(["run", "rolling", "--duration", "0.3", "--video", str(video), "--json", str(out)], env=no_gl)
    assert done.returncode == 0, done.stderr
    assert any("video disabled: no OpenGL context" in line for line in warning_lines(done.stderr)), done.stderr
    assert not video.exists()
    assert out.is_file()


def test_ctrl_c_writes_partial_json(tmp_path, monkeypatch, capsys):
    plan = ClosedLoop._plan
    calls = [0]

    def interrupting_plan(self, obs):
        calls[0] += 1
        if calls[0] > 6:
            raise KeyboardInterrupt
        return plan(self, obs)

    monkeypatch.setattr(ClosedLoop, "_plan", interrupting_plan)
    out = tmp_path / "partial.json"
    assert main(["run", "rolling", "--duration", "60", "--json", str(out)]) == 130
    result = json.loads(out.read_text())
    assert result["interrupted"] is True
    assert result["simulated_s"] == pytest.approx(6 / 30)
    assert result["metrics"]["drops"] == 0.0
    assert "interrupted" in capsys.readouterr().err


# --- parsing --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "axis"),
    [
        (["--axis", "-y"], "-y"),
        (["--axis=-y"], "-y"),
        (["--axis", "y"], "y"),
        (["--axis", "+z"], "+z"),
        ([], None),
    ],
)
def test_axis_parsing(argv, axis):
    args = build_parser().parse_args(_join_dashed_values(["run", "rolling", *argv, "--duration", "2"]))
    assert args.axis == axis
    assert args.duration == 2.0


def test_plain_axis_means_positive():
    assert RollingTask(build_scene(), None, "y").axis_name == "+y"


# --- user errors: one line, exit code 2 -----------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["run", "juggling"], "rolling"),  # the valid names are listed
        (["run", "rolling", "--axis", "-q"], "unknown axis"),
        (["run", "rolling", "--axis", "w"], "unknown axis"),
        (["run", "rolling", "--duration", "0"], "--duration"),
        (["run", "rolling", "--duration", "-3"], "--duration"),
        (["run", "rolling", "--duration", "nan"], "--duration"),
        (["run", "rolling", "--duration", "inf"], "--duration"),
        (["run", "rolling", "--model", "official"], "--model-path"),
        (["run", "rolling", "--model", "official", "--model-path", "/no/such/faive_hand.xml"], "not found"),
        (["run", "rolling", "--model", "nope"], "--model"),
        (["run", "rolling", "--json", "/no/such/dir/out.json"], "does not exist"),
        (["run"], "TASK"),
        ([], "COMMAND"),
        (["bench", "planner", "--ks", "4,x"], "--ks"),
        (["bench", "planner", "--ks", "0"], "--ks"),
        (["run", "rolling", "--plan-iterations", "0"], "--plan-iterations"),
        (["run", "flipping", "--noise-correlation", "1"], "--noise-correlation"),
        (["run", "flipping", "--noise-correlation", "nan"], "--noise-correlation"),
        (["run", "flipping", "--shared-actuators", "index_mcp,wrist"], "unknown actuator 'wrist'"),
        (["run", "flipping", "--shared-actuators", "panda_joint4"], "unknown actuator"),  # no arm here
        (["run", "flipping", "--shared-actuators", ","], "no actuators"),
        (["run", "flipping", "--hold-sends", "yes"], "--hold-sends"),
    ],
)
def test_user_errors(argv, fragment, capsys):
    assert main(argv) == 2
    assert fragment in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        ("in_hand = [nan, 1.0, 1.0]\n", "finite"),
        ("orientation = nan\n", "finite"),
        ("in_hand = [-1.0, 1.0, 1.0]\n", ">= 0"),
        ("spin = 3.0\n", "unknown key"),
        ("in_hand = [1, 2\n", "not valid TOML"),
    ],
)
def test_bad_weights_files(tmp_path, capsys, content, fragment):
    weights = tmp_path / "w.toml"
    weights.write_text(content)
    assert main(["run", "rolling", "--duration", "1", "--weights", str(weights)]) == 2
    assert fragment in one_error_line(capsys.readouterr().err)


def test_missing_weights_file(tmp_path, capsys):
    assert main(["run", "rolling", "--weights", str(tmp_path / "missing.toml")]) == 2
    assert "not found" in one_error_line(capsys.readouterr().err)


def test_registry():
    assert TASKS["rolling"] is RollingTask
    scene = build_scene()
    with pytest.raises(TaskError, match="choose from catching, flipping, flipping_arm, rolling"):
        make_task("nope", scene)
    with pytest.raises(TaskError, match="does not take"):
        make_task("rolling", scene, None, speed=2.0)
    assert make_task("rolling", scene, None, axis="-x").axis_name == "-x"


def test_real_exit_codes_in_subprocess(tmp_path):
    bad = run_cli(["run", "juggling", "--axis", "-y"])
    assert bad.returncode == 2
    assert "unknown task 'juggling'" in one_error_line(bad.stderr)
    assert "Traceback" not in bad.stderr

    out = tmp_path / "out.json"
    good = run_cli(["run", "rolling", "--axis", "-y", "--duration", "0.3", "--json", str(out)])
    assert good.returncode == 0, good.stderr
    assert good.stderr == ""
    assert json.loads(out.read_text())["config"]["task_options"]["axis"] == "-y"


# --- official model and bench ---------------------------------------------------------------


def test_official_model_runs(official_model_path, tmp_path):
    out = tmp_path / "official.json"
    argv = ["run", "rolling", "--model", "official", "--model-path", str(official_model_path)]
    assert main([*argv, "--duration", "0.5", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["config"]["scene"]["hand"] == "official"
    assert result["timing"]["planner_iterations"] == 15 * result["config"]["planner"]["iterations"]


def test_bench_planner_tiny(tmp_path, capsys):
    out = tmp_path / "bench.json"
    argv = ["bench", "planner", "--ks", "4", "--iterations", "3", "--warmup", "0.3", "--rtf-duration", "0.3"]
    assert main([*argv, "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert "max_k_at_30hz" in result and isinstance(result["max_k_at_30hz"], int)
    (row,) = result["planner"]
    assert row["k"] == 4 and row["iterations"] == 3
    assert {"median_plan_ms", "median_rollout_ms", "overhead_ratio"} <= set(row)
    assert {"platform", "cpu_count", "processor", "mujoco", "nthread"} <= set(result["machine"])
    assert "realtime_factor" in result["lockstep"]
    assert "max K at 30 Hz" in capsys.readouterr().out


def test_planner_flags_override_the_task_defaults(tmp_path):
    out = tmp_path / "out.json"
    argv = ["run", "rolling", "--axis", "-y", "--duration", "0.2", "--sigma", "0.3", "--samples", "4"]
    assert main([*argv, "--knots", "3", "--order", "1", "--json", str(out)]) == 0
    planner = json.loads(out.read_text())["config"]["planner"]
    assert planner == {
        **RollingTask.defaults_for(axis="-y")[1].model_dump(),
        "sigma": 0.3,
        "num_samples": 4,
        "num_knots": 3,
        "order": 1,
    }


NUMERIC_PLANNER_FLAGS = [
    (flag, field) for flag, field in PLANNER_FLAGS.items() if flag not in TEXT_FLAGS + SWITCH_FLAGS
]


def _parse_planner_flag(flag: str, value: float) -> object:
    args = build_parser().parse_args(["run", "rolling", f"--{flag.replace('_', '-')}={value!r}"])
    return getattr(args, flag)


@pytest.mark.parametrize(("flag", "field"), NUMERIC_PLANNER_FLAGS)
def test_planner_flag_limits_are_the_config_fields_limits(flag, field):
    """Each end: an inclusive limit parses, the next value beyond it (or an exclusive limit) does not."""
    info = parameter_field(field)
    limits = field_limits(info)
    assert ("ge" in limits or "gt" in limits) and ("le" in limits or "lt" in limits)
    for key, bound in limits.items():
        outward = -1 if key in ("ge", "gt") else 1
        if key in ("ge", "le"):
            assert _parse_planner_flag(flag, bound) == bound
            bound = bound + outward if info.annotation is int else math.nextafter(bound, outward * math.inf)
        with pytest.raises(UsageError):
            _parse_planner_flag(flag, bound)


@pytest.mark.parametrize(("flag", "field"), NUMERIC_PLANNER_FLAGS)
def test_planner_flag_help_is_the_config_fields_description(flag, field):
    run = build_parser()._subparsers._group_actions[0].choices["run"]
    (action,) = [a for a in run._actions if a.dest == flag]
    assert action.help == parameter_field(field).description


def test_iterations_flag_plans_several_times_per_control_step(tmp_path):
    out = tmp_path / "out.json"
    assert main(["run", "rolling", "--duration", "0.2", "--plan-iterations", "3", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["config"]["planner"]["iterations"] == 3
    assert result["timing"]["planner_iterations"] == 3 * 6  # 6 control steps in 0.2 s


def test_noise_correlation_flag_reaches_the_planner(tmp_path):
    out = tmp_path / "out.json"
    assert main(["run", "flipping", "--duration", "0.1", "--noise-correlation", "0.5", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["config"]["planner"]["noise_correlation"] == 0.5


def test_hold_sends_flag_reaches_the_planner(tmp_path):
    out = tmp_path / "out.json"
    assert main(["run", "flipping", "--duration", "0.1", "--hold-sends", "on", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["config"]["planner"]["hold_sends"] is True


@pytest.mark.parametrize(
    ("task", "value", "expected"),
    [
        ("flipping", "index_mcp, middle_mcp", [3, 5]),
        ("flipping_arm", "all", None),  # overrides the arm's fingers-only default
        ("flipping_arm", "thumb_cmc,panda_joint6", [0, 12]),
    ],
)
def test_shared_actuators_flag_names_the_actuators_of_the_shared_draw(task, value, expected, tmp_path):
    out = tmp_path / "out.json"
    argv = ["run", task, "--duration", "0.05", "--shared-actuators", value, "--json", str(out)]
    assert main(argv) == 0
    assert json.loads(out.read_text())["config"]["planner"]["shared_noise_actuators"] == expected


def test_bad_planner_override_is_a_config_error():
    with pytest.raises(ConfigError, match="bad planner setting num_samples"):
        run_task(RunSpec("rolling", axis="-y", duration=0.1, seed=0, planner={"num_samples": 0}))


def test_a_lookahead_outside_real_time_is_one_line_and_exit_2(capsys) -> None:
    assert main(["run", "rolling", "--duration", "1", "--lookahead", "auto"]) == 2
    assert capsys.readouterr().err.strip() == "dexmpc: error: a lookahead is only used in real time (--realtime)"
