"""Motion-capture sensing: the ball's markers, the RANSAC sphere-fit tracker and `dexmpc bench tracker`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import one_error_line
from pydantic import ValidationError

from dexmpc.cli.main import main
from dexmpc.cost.residuals import axis_angle_quat
from dexmpc.models.scene import BALL_RADIUS
from dexmpc.runtime.bench_tracker import bench_tracker
from dexmpc.sensing.markers import MARKER_RADIUS, MarkerCapture, MarkerFrame, MarkerNoise, marker_layout
from dexmpc.sensing.tracker import BallTracker, TrackerConfig, distinct_triples

CLEAN = MarkerNoise(noise_std_m=0.0, occluded_fraction=0.0, dropout_probability=0.0, outlier_fraction=0.0)
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
CENTRE = np.array([0.05, -0.02, 0.3])
TILTED = axis_angle_quat(np.array([1.0, 2.0, 0.5]), 0.7)


def _tracker(capture: MarkerCapture, seed: int = 0, **config) -> BallTracker:
    return BallTracker(capture.marker_sphere_radius, TrackerConfig(**config), seed=seed)


def _moving_ball(capture: MarkerCapture, tracker: BallTracker, velocity: np.ndarray, frames: int):
    estimate = None
    for i in range(frames):
        t = i / 100.0
        estimate = tracker.update(capture.capture(t, CENTRE + velocity * t, IDENTITY))
    return estimate


# --- markers --------------------------------------------------------------------------------


def test_markers_lie_on_the_ball_surface_plus_the_marker_radius():
    layout = marker_layout()
    assert layout.shape == (28, 3)
    np.testing.assert_allclose(np.linalg.norm(layout, axis=1), BALL_RADIUS + MARKER_RADIUS, atol=1e-12)


def test_markers_are_evenly_spread():
    layout = marker_layout()
    gaps = np.linalg.norm(layout[:, None] - layout[None], axis=2) + np.eye(28)
    nearest = gaps.min(axis=1)
    assert nearest.max() / nearest.min() < 1.5


def test_clean_capture_returns_every_marker_at_its_rotated_place():
    frame = MarkerCapture(CLEAN).capture(0.0, CENTRE, TILTED)
    assert len(frame.points) == 28
    np.testing.assert_allclose(
        np.linalg.norm(frame.points - CENTRE, axis=1), BALL_RADIUS + MARKER_RADIUS, atol=1e-12
    )


def test_occluder_hides_the_markers_facing_it():
    noise = CLEAN.model_copy(update={"occluded_fraction": 0.5})
    frame = MarkerCapture(noise).capture(0.0, CENTRE, TILTED)
    assert np.all((frame.points - CENTRE) @ np.array(noise.occluder_direction) <= 1e-12)


def test_markers_facing_away_from_every_camera_are_hidden():
    noise = CLEAN.model_copy(update={"camera_directions": ((1.0, 0.0, 0.0),)})
    frame = MarkerCapture(noise).capture(0.0, CENTRE, TILTED)
    assert np.all(frame.points[:, 0] - CENTRE[0] > 0.0)


def test_ghosts_make_up_the_outlier_fraction_of_the_points():
    noise = CLEAN.model_copy(update={"outlier_fraction": 0.3})
    frame = MarkerCapture(noise).capture(0.0, CENTRE, IDENTITY)
    assert len(frame.points) == 28 + 12  # 12 / 40 = 0.3


def test_dropouts_lose_markers_at_their_probability():
    capture = MarkerCapture(CLEAN.model_copy(update={"dropout_probability": 0.5}), seed=3)
    counts = [len(capture.capture(i / 100, CENTRE, IDENTITY).points) for i in range(200)]
    assert 12.0 < np.mean(counts) < 16.0


def test_a_frame_arrives_its_latency_after_its_capture():
    frame = MarkerCapture(MarkerNoise(latency_s=0.004)).capture(1.5, CENTRE, IDENTITY)
    assert frame.arrival_time == pytest.approx(1.504)


def test_frames_are_numbered_in_capture_order():
    capture = MarkerCapture()
    assert [capture.capture(i / 100, CENTRE, IDENTITY).frame for i in range(3)] == [0, 1, 2]


def test_capture_is_reproducible_for_a_seed():
    first = MarkerCapture(seed=7).capture(0.0, CENTRE, TILTED)
    again = MarkerCapture(seed=7).capture(0.0, CENTRE, TILTED)
    np.testing.assert_array_equal(first.points, again.points)


@pytest.mark.parametrize(
    "bad",
    [
        {"noise_std_m": -0.001},
        {"occluded_fraction": 1.0},
        {"outlier_fraction": float("nan")},
        {"occluder_direction": (0.0, 0.0, 0.0)},
        {"camera_directions": ()},
        {"latency": 0.01},  # unknown key
    ],
)
def test_marker_noise_rejects_bad_settings(bad):
    with pytest.raises(ValidationError):
        MarkerNoise(**bad)


# --- tracker --------------------------------------------------------------------------------


def test_distinct_triples_never_repeat_an_index():
    triples = distinct_triples(4, 5000, np.random.default_rng(0))
    assert all(len(set(row)) == 3 for row in triples.tolist())


def test_exact_points_give_the_centre_within_a_micrometre():
    capture = MarkerCapture(CLEAN)
    estimate = _tracker(capture).update(capture.capture(0.0, CENTRE, TILTED))
    assert np.linalg.norm(estimate.fit.centre - CENTRE) < 1e-6


def test_noise_outliers_and_occlusion_leave_the_centre_within_two_millimetres():
    capture = MarkerCapture(MarkerNoise(), seed=1)  # defaults: 0.5 mm, half occluded, 30 % ghosts
    tracker = _tracker(capture, seed=1)
    errors = []
    for i in range(50):
        quat = axis_angle_quat(np.array([0.3, 1.0, 0.2]), 0.1 * i)
        estimate = tracker.update(capture.capture(i / 100, CENTRE, quat))
        errors.append(np.linalg.norm(estimate.fit.centre - CENTRE))
    assert max(errors) < 0.002


def test_ghosts_are_not_inliers():
    capture = MarkerCapture(CLEAN.model_copy(update={"outlier_fraction": 0.3}), seed=2)
    frame = capture.capture(0.0, CENTRE, TILTED)
    fit = _tracker(capture).update(frame).fit
    on_sphere = np.abs(np.linalg.norm(frame.points - CENTRE, axis=1) - capture.marker_sphere_radius) < 1e-9
    np.testing.assert_array_equal(fit.inliers, on_sphere)


def test_too_few_points_before_any_fit_gives_no_estimate():
    capture = MarkerCapture(CLEAN)
    points = capture.capture(0.0, CENTRE, IDENTITY).points[:3]
    estimate = _tracker(capture).update(MarkerFrame(points, 0, 0.0, 0.0))
    assert (estimate.fit, estimate.position, estimate.stale, estimate.age_s) == (None, None, True, float("inf"))


def test_too_few_inliers_after_a_fit_gives_a_stale_prediction_with_its_age():
    capture = MarkerCapture(CLEAN)
    tracker = _tracker(capture)
    tracker.update(capture.capture(0.0, CENTRE, IDENTITY))
    ghosts_only = MarkerFrame(CENTRE + np.array([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]), 1, 0.03, 0.03)
    estimate = tracker.update(ghosts_only)
    assert (estimate.fit is None, estimate.stale, estimate.age_s) == (True, True, pytest.approx(0.03))


def test_a_fit_after_a_stale_spell_is_fresh_again():
    capture = MarkerCapture(CLEAN)
    tracker = _tracker(capture)
    tracker.update(capture.capture(0.0, CENTRE, IDENTITY))
    tracker.update(MarkerFrame(np.zeros((0, 3)), 1, 0.01, 0.01))
    estimate = tracker.update(capture.capture(0.02, CENTRE, IDENTITY))
    assert (estimate.stale, estimate.age_s) == (False, 0.0)


def test_velocity_converges_for_a_ball_at_constant_velocity():
    capture = MarkerCapture(MarkerNoise(), seed=4)
    velocity = np.array([1.5, -0.8, 0.4])
    estimate = _moving_ball(capture, _tracker(capture, seed=4), velocity, 100)
    assert np.linalg.norm(estimate.velocity - velocity) < 0.05


def test_estimate_at_a_later_time_extrapolates_the_motion():
    capture = MarkerCapture(MarkerNoise(), seed=5)
    velocity = np.array([-1.0, 0.5, 0.0])
    tracker = _tracker(capture, seed=5)
    _moving_ball(capture, tracker, velocity, 100)  # last frame at 0.99 s
    tick = 0.99 + 1 / 30  # the planner's next 30 Hz tick
    ahead = tracker.estimate_at(tick)
    assert np.linalg.norm(ahead.position - (CENTRE + velocity * tick)) < 0.003


def test_ballistic_filter_follows_a_falling_ball():
    capture = MarkerCapture(MarkerNoise(), seed=6)
    tracker = _tracker(capture, seed=6, gravity=(0.0, 0.0, -9.81))
    g = np.array([0.0, 0.0, -9.81])
    for i in range(60):
        t = i / 100
        estimate = tracker.update(capture.capture(t, CENTRE + 0.5 * g * t * t, IDENTITY))
    assert np.linalg.norm(estimate.velocity - g * 0.59) < 0.05


def _still_ball(capture: MarkerCapture, tracker: BallTracker, frames: int = 10) -> None:
    for i in range(frames):
        tracker.update(capture.capture(i / 100, CENTRE, IDENTITY))


JUMP = np.array([0.08, 0.0, 0.0])  # farther than the gate (5 cm) from the ball


def test_one_fit_far_from_the_track_is_held_back():
    """A sphere through ghost points far from the ball: the filter leaves it out and predicts on."""
    capture = MarkerCapture(CLEAN)
    tracker = _tracker(capture)
    _still_ball(capture, tracker)
    estimate = tracker.update(capture.capture(0.1, CENTRE + JUMP, IDENTITY))
    assert (estimate.fit is not None, estimate.held_back, estimate.stale) == (True, True, True)
    assert np.linalg.norm(estimate.position - CENTRE) < 1e-3


def test_the_track_goes_on_at_the_ball_after_a_held_back_fit():
    capture = MarkerCapture(CLEAN)
    tracker = _tracker(capture)
    _still_ball(capture, tracker)
    tracker.update(capture.capture(0.1, CENTRE + JUMP, IDENTITY))
    estimate = tracker.update(capture.capture(0.11, CENTRE, IDENTITY))
    assert (estimate.held_back, estimate.stale) == (False, False)
    assert np.linalg.norm(estimate.velocity) < 0.05  # the far fit left no trace in the velocity


def test_two_agreeing_far_fits_in_a_row_start_a_new_track_there():
    """The ball itself moved (struck, or put back on the palm): the second fit starts a new track."""
    capture = MarkerCapture(CLEAN)
    tracker = _tracker(capture)
    _still_ball(capture, tracker)
    tracker.update(capture.capture(0.1, CENTRE + JUMP, IDENTITY))
    estimate = tracker.update(capture.capture(0.11, CENTRE + JUMP, IDENTITY))
    assert (estimate.held_back, estimate.stale) == (False, False)
    assert np.linalg.norm(estimate.position - (CENTRE + JUMP)) < 1e-3


def test_without_a_gate_every_fit_is_taken():
    capture = MarkerCapture(CLEAN)
    tracker = _tracker(capture, gate_m=None)
    _still_ball(capture, tracker)
    estimate = tracker.update(capture.capture(0.1, CENTRE + JUMP, IDENTITY))
    assert (estimate.held_back, estimate.stale) == (False, False)
    assert np.linalg.norm(estimate.position - CENTRE) > 0.5 * np.linalg.norm(JUMP)  # the filter followed it


def test_frames_out_of_time_order_are_refused():
    capture = MarkerCapture(CLEAN)
    tracker = _tracker(capture)
    tracker.update(capture.capture(0.1, CENTRE, IDENTITY))
    with pytest.raises(ValueError, match="older"):
        tracker.update(capture.capture(0.05, CENTRE, IDENTITY))


def test_tracker_is_reproducible_for_a_seed():
    frame = MarkerCapture(MarkerNoise(), seed=8).capture(0.0, CENTRE, TILTED)
    first = BallTracker(BALL_RADIUS + MARKER_RADIUS, seed=9).update(frame).fit
    again = BallTracker(BALL_RADIUS + MARKER_RADIUS, seed=9).update(frame).fit
    np.testing.assert_array_equal(first.centre, again.centre)


# --- bench ----------------------------------------------------------------------------------


def test_bench_at_the_defaults_meets_the_papers_figures():
    result = bench_tracker(frames=300, seed=0)
    assert result["error_mm_mean"] < 5.0 and result["error_mm_std"] < 1.0


def test_bench_tracker_command_writes_its_json(tmp_path, capsys):
    out = tmp_path / "tracker.json"
    assert main(["bench", "tracker", "--frames", "50", "--json", str(out)]) == 0
    keys = {"error_mm_mean", "error_mm_std", "error_mm_p99", "no_fit_fraction", "time_per_frame_ms", "settings"}
    assert keys <= set(json.loads(out.read_text()))


def test_bench_tracker_takes_its_settings_from_the_flags(tmp_path, capsys):
    out = tmp_path / "tracker.json"
    argv = ["bench", "tracker", "--frames", "20", "--seed", "3", "--occlusion", "0.2", "--outliers", "0.1"]
    assert main([*argv, "--noise-mm", "1", "--max-speed", "2", "--json", str(out)]) == 0
    settings = json.loads(out.read_text())["settings"]
    noise = settings["noise"]
    got = (settings["seed"], noise["occluded_fraction"], noise["outlier_fraction"], noise["noise_std_m"])
    assert (*got, settings["max_speed_mps"]) == (3, 0.2, 0.1, 0.001, 2.0)


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--frames", "0"], "--frames"),
        (["--occlusion", "1"], "--occlusion"),
        (["--outliers", "-0.1"], "--outliers"),
        (["--noise-mm", "nan"], "--noise-mm"),
        (["--max-speed", "fast"], "--max-speed"),
        (["--seed", "-1"], "--seed"),
        (["--json", "/no/such/dir/t.json"], "does not exist"),
    ],
)
def test_bench_tracker_bad_options(argv, fragment, capsys):
    assert main(["bench", "tracker", *argv]) == 2
    assert fragment in one_error_line(capsys.readouterr().err)
