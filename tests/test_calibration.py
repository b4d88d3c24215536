"""Calibration from logs: the run log, the widened model, --hand-params and `dexmpc calibrate`."""

from __future__ import annotations

import json
from dataclasses import replace

import mujoco
import numpy as np
import pytest
from conftest import one_error_line

from dexmpc.calibration.fit import candidate_scene
from dexmpc.calibration.log import load_log
from dexmpc.calibration.replay import errors_mm, initial_states, log_windows, predict
from dexmpc.cli.main import main
from dexmpc.models.p0_params import HandParams
from dexmpc.models.scene import SceneOptions, build_scene

LOG_SECONDS = 3.0
RAISED_M = 0.010  # a calibrated palm this much higher than the drawing's


def _run(*args: str) -> int:
    return main(["run", "rolling", "--lockstep", "--nthread", "1", *args])


@pytest.fixture(scope="module")
def perturbed_log(tmp_path_factory):
    """3 s of rolling on our model with half its friction, full feedback."""
    path = tmp_path_factory.mktemp("logs") / "friction_half.npz"
    perturb = ["--plant", "perturbed", "--perturb", "friction=0.5"]
    assert _run("--duration", str(LOG_SECONDS), "--seed", "1", *perturb, "--log", str(path)) == 0
    return path


@pytest.fixture(scope="module")
def joint_free_log(perturbed_log, tmp_path_factory):
    """The perturbed log without its joint measurements (as a hand that measures none would log)."""
    path = tmp_path_factory.mktemp("logs") / "no_joints.npz"
    with np.load(perturbed_log) as npz:
        data = {name: npz[name] for name in npz.files if name not in ("hand_qpos", "hand_qvel")}
    header = json.loads(str(data.pop("header")))
    header["fields"] = [f for f in header["fields"] if f not in ("hand_qpos", "hand_qvel")]
    np.savez(path, header=np.array(json.dumps(header)), **data)
    return path


@pytest.fixture(scope="module")
def friction_fit(perturbed_log, tmp_path_factory):
    """`dexmpc calibrate` of the friction factor on the perturbed log: (exit code, parameters file)."""
    out = tmp_path_factory.mktemp("fit") / "params.toml"
    code = main(["calibrate", str(perturbed_log), "--params", "friction", "--trials", "10", "--out", str(out)])
    return code, out


def _calibrate(log, out, *extra: str) -> int:
    return main(["calibrate", str(log), "--params", "friction", "--trials", "2", "--out", str(out), *extra])


# --- the log ---------------------------------------------------------------------------------


def test_a_short_run_log_loads_back_with_one_row_per_control_step(perturbed_log):
    log = load_log(perturbed_log)
    n = round(LOG_SECONDS * 30)
    shapes = (log.time.shape, log.ctrl.shape, log.ball_pos.shape, log.hand_qpos.shape, log.hand_qvel.shape)
    assert shapes == ((n,), (n, 11), (n, 3), (n, 11), (n, 11))


def test_the_log_header_names_the_plant_and_the_measured_fields(perturbed_log):
    header = load_log(perturbed_log).header
    assert (header["plant"]["perturb"], set(header["fields"])) == (
        {"friction": 0.5},
        {"time", "ctrl", "ball_pos", "segment", "hand_qpos", "hand_qvel"},
    )


def test_a_markers_run_logs_the_trackers_ball(tmp_path):
    path = tmp_path / "markers.npz"
    assert _run("--duration", "0.5", "--feedback", "markers", "--log", str(path)) == 0
    assert load_log(path).header["ball_observed_by"] == "tracker"


def test_a_log_that_cannot_be_written_fails_before_the_run(tmp_path, capsys):
    assert _run("--duration", "0.5", "--log", str(tmp_path / "missing" / "x.npz")) == 2
    assert "cannot write log" in one_error_line(capsys.readouterr().err)


# --- the widened model and --hand-params -----------------------------------------------------------


def test_a_palm_tilt_turns_the_palm_geom():
    flat = build_scene().model.geom("palm").quat.copy()
    tilted = build_scene(SceneOptions(hand_params=replace(HandParams(), palm_tilt_deg=27.0))).model.geom("palm").quat
    assert not np.allclose(flat, tilted)


def test_a_palm_roll_raises_the_palms_pinky_side():
    """+palm_roll_deg turns the palm's normal toward the thumb (-y): its pinky side (+y) stands higher."""
    quat = build_scene(SceneOptions(hand_params=replace(HandParams(), palm_roll_deg=10.0))).model.geom("palm").quat
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, quat)
    assert rotation.reshape(3, 3)[:, 2] == pytest.approx([0.0, -np.sin(np.radians(10.0)), np.cos(np.radians(10.0))])


@pytest.mark.parametrize(
    "field, expected", [("knuckle_x_offset", [0.01, 0.0, 0.0]), ("knuckle_y_offset", [0.0, 0.01, 0.0])]
)
def test_a_knuckle_offset_moves_the_finger_bases(field, expected):
    def base(params):
        return build_scene(SceneOptions(hand_params=params)).model.body("index_base").pos.copy()

    moved = base(replace(HandParams(), **{field: 0.01})) - base(HandParams())
    assert np.allclose(moved, expected)


@pytest.fixture(scope="module")
def raised_log(tmp_path_factory):
    """1.5 s of rolling planned on, and played by, our model with its palm RAISED_M higher."""
    folder = tmp_path_factory.mktemp("raised")
    params, path = folder / "raised.toml", folder / "raised.npz"
    params.write_text(f"[hand]\npalm_z_offset = {RAISED_M}\n")
    assert _run("--duration", "1.5", "--hand-params", str(params), "--log", str(path)) == 0
    return load_log(path)


def test_a_log_measures_the_ball_from_the_drawings_palm_point_on_a_raised_palm(raised_log):
    """The ball at rest on the raised palm is logged RAISED_M up."""
    assert raised_log.ball_pos[0][2] == pytest.approx(RAISED_M, abs=1e-3)  # placed within +-3 mm in x, y


def test_a_log_of_a_raised_palm_replays_on_that_model(raised_log):
    """Replayed on the model that made it, the log is predicted within a few mm (measured from the
    target instead of the fixed reference it would be off by the palm's 10 mm)."""
    windows = log_windows(raised_log, 0.25)
    scene = candidate_scene(raised_log, {"palm_z_offset": RAISED_M}, {})
    assert errors_mm(predict(scene, windows), windows).mean() < 3.0


def test_a_logged_position_is_one_point_whatever_the_candidates_palm(perturbed_log):
    """Replay puts a logged ball at the same world point on a candidate whose palm moved."""
    windows = log_windows(load_log(perturbed_log), 0.25)
    moved = SceneOptions(hand_params=replace(HandParams(), palm_z_offset=0.012, palm_tilt_deg=20.0))
    balls = []
    for options in (SceneOptions(), moved):
        scene = build_scene(options)
        adr = 1 + scene.ball_qpos.start  # a state is [time, qpos, ...]
        balls.append(initial_states(scene, windows)[:, adr : adr + 3])
    np.testing.assert_allclose(balls[0], balls[1], atol=1e-12)


def test_hand_params_at_their_defaults_give_bit_identical_metrics(tmp_path):
    params = tmp_path / "defaults.toml"
    params.write_text("[hand]\npalm_tilt_deg = 0.0\nknuckle_z_offset = 0.0\n[physics]\nfriction = 1.0\n")
    plain, calibrated = tmp_path / "plain.json", tmp_path / "calibrated.json"
    assert _run("--duration", "0.5", "--json", str(plain)) == 0
    assert _run("--duration", "0.5", "--hand-params", str(params), "--json", str(calibrated)) == 0
    assert json.loads(plain.read_text())["metrics"] == json.loads(calibrated.read_text())["metrics"]


def test_an_unknown_hand_parameter_is_one_line(tmp_path, capsys):
    params = tmp_path / "bad.toml"
    params.write_text("[hand]\npalm_tilt = 3.0\n")
    assert _run("--duration", "0.5", "--hand-params", str(params)) == 2
    assert "unknown hand parameter 'palm_tilt'" in one_error_line(capsys.readouterr().err)


# --- dexmpc calibrate ----------------------------------------------------------------------------


def test_calibrating_recovers_the_friction_factor(friction_fit):
    from dexmpc.calibration.params import load_hand_params

    code, out = friction_fit
    assert code == 0
    assert load_hand_params(out).physics["friction"] == pytest.approx(0.5, abs=0.15)


def test_calibrating_reduces_the_prediction_error(friction_fit):
    import tomllib

    fit = tomllib.loads(friction_fit[1].read_text())["fit"]
    assert fit["fit_after_mm"] < 0.9 * fit["fit_before_mm"]


def test_a_resumed_study_runs_only_the_remaining_trials(perturbed_log, tmp_path, capsys):
    study = tmp_path / "study.db"
    assert _calibrate(perturbed_log, tmp_path / "a.toml", "--study", str(study)) == 0
    capsys.readouterr()
    assert _calibrate(perturbed_log, tmp_path / "b.toml", "--study", str(study), "--trials", "3") == 0
    assert capsys.readouterr().err.count("trial ") == 1


def _start_file(tmp_path, friction: float, tilt_deg: float = 4.0):
    start = tmp_path / "start.toml"
    start.write_text(f"[hand]\npalm_tilt_deg = {tilt_deg}\n[physics]\nfriction = {friction}\n")
    return start


def test_a_refined_calibration_begins_at_its_starts_error(perturbed_log, tmp_path):
    import tomllib

    from dexmpc.calibration.fit import Problem, load_parameters

    start, out = _start_file(tmp_path, friction=0.6, tilt_deg=4.0), tmp_path / "params.toml"
    assert _calibrate(perturbed_log, out, "--start", str(start), "--stride", "4") == 0
    # the start's model replayed without the start mechanism: both of its values given directly
    table = load_parameters()
    direct = Problem([load_log(perturbed_log)], 0.25, 4)
    expected = direct.error_mm([table["palm_tilt_deg"], table["friction"]], {"palm_tilt_deg": 4.0, "friction": 0.6})
    assert tomllib.loads(out.read_text())["fit"]["fit_before_mm"] == pytest.approx(expected, abs=1e-3)


def test_a_refined_calibration_keeps_what_its_start_sets_and_it_does_not_fit(perturbed_log, tmp_path):
    from dexmpc.calibration.params import load_hand_params

    start, out = _start_file(tmp_path, friction=0.6, tilt_deg=4.0), tmp_path / "params.toml"
    assert _calibrate(perturbed_log, out, "--start", str(start)) == 0
    assert load_hand_params(out).hand.palm_tilt_deg == 4.0


def test_a_small_first_step_keeps_the_first_trials_near_the_start(perturbed_log, tmp_path):
    import optuna

    from dexmpc.calibration.fit import STUDY_NAME

    start, study = _start_file(tmp_path, friction=0.6), tmp_path / "study.db"
    args = ("--start", str(start), "--study", str(study), "--trials", "4", "--step", "0.01")
    assert _calibrate(perturbed_log, tmp_path / "params.toml", *args) == 0
    trials = optuna.load_study(study_name=STUDY_NAME, storage=f"sqlite:///{study}").trials
    assert all(abs(t.params["friction"] / 0.6 - 1.0) < 0.1 for t in trials)


@pytest.mark.parametrize("step", ["0", "1.5"])
def test_a_first_step_outside_zero_to_one_is_one_line(perturbed_log, tmp_path, capsys, step):
    assert _calibrate(perturbed_log, tmp_path / "params.toml", "--step", step) == 2
    assert "--step" in one_error_line(capsys.readouterr().err)


def test_a_start_outside_the_bounds_is_one_line_and_overwrites_nothing(perturbed_log, tmp_path, capsys):
    start, out = _start_file(tmp_path, friction=5.0), tmp_path / "params.toml"
    out.write_text("kept")
    assert _calibrate(perturbed_log, out, "--start", str(start)) == 2
    error = one_error_line(capsys.readouterr().err)
    assert ("friction = 5 lies outside its bounds" in error, out.read_text()) == (True, "kept")


def test_a_file_that_is_not_a_log_is_one_line_and_overwrites_nothing(tmp_path, capsys):
    fake, out = tmp_path / "fake.npz", tmp_path / "params.toml"
    fake.write_text("not a log")
    out.write_text("kept")
    assert _calibrate(fake, out) == 2
    assert ("not a dexmpc run log" in one_error_line(capsys.readouterr().err), out.read_text()) == (True, "kept")


def test_an_unknown_parameter_is_one_line(perturbed_log, tmp_path, capsys):
    out = tmp_path / "params.toml"
    assert main(["calibrate", str(perturbed_log), "--params", "palm_tilt", "--out", str(out)]) == 2
    assert "unknown calibration parameter 'palm_tilt'" in one_error_line(capsys.readouterr().err)


def test_a_parameter_the_log_cannot_identify_is_one_line(joint_free_log, tmp_path, capsys):
    out = tmp_path / "params.toml"
    assert main(["calibrate", str(joint_free_log), "--params", "kp", "--out", str(out)]) == 2
    assert "cannot be fitted" in one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("bounds", ["low = 1.0\nhigh = 1.0", "low = 2.0\nhigh = 0.5"], ids=["empty", "inverted"])
def test_bounds_that_are_empty_or_inverted_are_one_line(perturbed_log, tmp_path, capsys, bounds):
    table = tmp_path / "parameters.toml"
    table.write_text(f'[friction]\ntarget = "physics"\n{bounds}\n')
    assert _calibrate(perturbed_log, tmp_path / "params.toml", "--parameters", str(table)) == 2
    assert "empty or inverted" in one_error_line(capsys.readouterr().err)


def test_a_window_of_zero_is_one_line(perturbed_log, tmp_path, capsys):
    assert _calibrate(perturbed_log, tmp_path / "params.toml", "--window", "0") == 2
    assert "--window" in one_error_line(capsys.readouterr().err)


def test_an_output_that_cannot_be_written_is_one_line(perturbed_log, tmp_path, capsys):
    assert _calibrate(perturbed_log, tmp_path / "missing" / "params.toml") == 2
    assert "cannot write parameters" in one_error_line(capsys.readouterr().err)


def test_the_plot_is_written(perturbed_log, tmp_path):
    plot = tmp_path / "fit.png"
    assert _calibrate(perturbed_log, tmp_path / "params.toml", "--plot", str(plot)) == 0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("name", ["hand.toml", "hand_+x.toml", "hand_-x.toml"])
def test_the_shipped_twin_calibrations_are_hand_parameter_files_with_a_sloped_palm(repo_root, name):
    from dexmpc.calibration.params import load_hand_params

    calibration = load_hand_params(repo_root / "examples" / "twin" / name)
    assert calibration.hand.palm_tilt_deg > 20.0
