"""Tracker benchmark: synthetic marker frames of a ball moving through a workspace, the BallTracker's
centre error against the true centre, how often it finds no fit, and its time per frame.

The ball flies at constant velocity in a cube, bouncing off its walls, with a new random velocity
(speed uniform up to `max_speed`) and spin every 0.2-1 s; frames at `rate_hz`. Frames are made
first and only `BallTracker.update` is timed. No MuJoCo simulation is involved.
"""

from __future__ import annotations

import time as wallclock
from collections.abc import Callable

import numpy as np

from dexmpc.cost.residuals import axis_angle_quat, quat_multiply
from dexmpc.models.scene import BALL_RADIUS
from dexmpc.runtime.bench import machine_info
from dexmpc.sensing.markers import MARKER_COUNT, MARKER_RADIUS, MarkerCapture, MarkerNoise
from dexmpc.sensing.tracker import BallTracker, TrackerConfig

WORKSPACE_HALF_WIDTH_M = 0.15
MAX_SPIN_RAD_S = 20.0
SEGMENT_S = (0.2, 1.0)
# the paper's tracker figures: centre error within 5 mm on average, its standard deviation under 1 mm
TARGET_MEAN_MM = 5.0
TARGET_STD_MM = 1.0

Progress = Callable[[str], None]


def random_trajectory(
    frames: int, rate_hz: float, max_speed: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Times (F,), centres (F, 3), quaternions (F, 4) and velocities (F, 3) of a ball bouncing in the
    workspace cube."""
    dt = 1.0 / rate_hz
    times = np.arange(frames) * dt
    centres = np.empty((frames, 3))
    velocities = np.empty((frames, 3))
    quats = np.empty((frames, 4))
    position = rng.uniform(-WORKSPACE_HALF_WIDTH_M, WORKSPACE_HALF_WIDTH_M, 3)
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    velocity = spin = np.zeros(3)
    next_change = 0.0
    for i, t in enumerate(times):
        if t >= next_change:
            direction = rng.normal(size=3)
            velocity = rng.uniform(0.0, max_speed) * direction / np.linalg.norm(direction)
            spin = rng.uniform(-MAX_SPIN_RAD_S, MAX_SPIN_RAD_S, 3)
            next_change = t + rng.uniform(*SEGMENT_S)
        centres[i], velocities[i], quats[i] = position, velocity, quat
        position = position + velocity * dt
        outside = np.abs(position) > WORKSPACE_HALF_WIDTH_M
        if outside.any():  # bounce: mirror the position into the cube and the velocity with it
            position = np.where(outside, np.sign(position) * 2 * WORKSPACE_HALF_WIDTH_M - position, position)
            velocity = np.where(outside, -velocity, velocity)
        angle = float(np.linalg.norm(spin)) * dt
        if angle > 0:
            quat = quat_multiply(axis_angle_quat(spin, angle), quat)
    return times, centres, quats, velocities


def bench_tracker(
    *,
    frames: int = 10_000,
    seed: int = 0,
    noise: MarkerNoise | None = None,
    config: TrackerConfig | None = None,
    max_speed: float = 3.0,
    rate_hz: float = 100.0,
    ball_radius: float = BALL_RADIUS,
    marker_radius: float = MARKER_RADIUS,
    on_progress: Progress | None = None,
) -> dict:
    noise = noise or MarkerNoise()
    config = config or TrackerConfig()
    progress = on_progress or (lambda _message: None)
    rng = np.random.default_rng(seed)
    times, centres, quats, velocities = random_trajectory(frames, rate_hz, max_speed, rng)
    capture = MarkerCapture(noise, ball_radius=ball_radius, marker_radius=marker_radius, seed=seed + 1)
    marker_frames = [capture.capture(t, c, q) for t, c, q in zip(times, centres, quats, strict=True)]
    tracker = BallTracker(capture.marker_sphere_radius, config, seed=seed + 2)

    progress(f"tracking {frames} frames")
    fit_error = np.full(frames, np.nan)
    filtered_error = np.full(frames, np.nan)
    velocity_error = np.full(frames, np.nan)
    seconds = np.empty(frames)
    for i, frame in enumerate(marker_frames):
        start = wallclock.perf_counter()
        estimate = tracker.update(frame)
        seconds[i] = wallclock.perf_counter() - start
        if estimate.fit is not None:
            fit_error[i] = np.linalg.norm(estimate.fit.centre - centres[i])
        if estimate.position is not None:
            filtered_error[i] = np.linalg.norm(estimate.position - centres[i])
            velocity_error[i] = np.linalg.norm(estimate.velocity - velocities[i])

    fitted = fit_error[~np.isnan(fit_error)] * 1e3
    points = np.array([len(f.points) for f in marker_frames])
    mean, std = (float(fitted.mean()), float(fitted.std())) if len(fitted) else (None, None)
    return {
        "error_mm_mean": mean,
        "error_mm_std": std,
        "error_mm_median": float(np.median(fitted)) if len(fitted) else None,
        "error_mm_p99": float(np.percentile(fitted, 99)) if len(fitted) else None,
        "error_mm_max": float(fitted.max()) if len(fitted) else None,
        "no_fit_fraction": float(1.0 - len(fitted) / frames),
        "filtered_error_mm_mean": float(np.nanmean(filtered_error) * 1e3),
        "filtered_error_mm_p99": float(np.nanpercentile(filtered_error, 99) * 1e3),
        "filtered_error_mm_max": float(np.nanmax(filtered_error) * 1e3),
        "held_back_fraction": tracker.held_back / frames,
        "velocity_error_mps_median": float(np.nanmedian(velocity_error)),
        "points_per_frame_mean": float(points.mean()),
        "time_per_frame_ms": float(seconds.mean() * 1e3),
        "time_per_frame_ms_p99": float(np.percentile(seconds, 99) * 1e3),
        "meets_target": mean is not None and mean < TARGET_MEAN_MM and std < TARGET_STD_MM,
        "target": {"error_mm_mean_below": TARGET_MEAN_MM, "error_mm_std_below": TARGET_STD_MM},
        "settings": {
            "frames": frames,
            "seed": seed,
            "rate_hz": rate_hz,
            "max_speed_mps": max_speed,
            "max_spin_rad_s": MAX_SPIN_RAD_S,
            "workspace_half_width_m": WORKSPACE_HALF_WIDTH_M,
            "markers": MARKER_COUNT,
            "ball_radius_m": ball_radius,
            "marker_radius_m": marker_radius,
            "noise": noise,
            "tracker": config,
        },
        "machine": {**machine_info(nthread=1), "numpy": np.__version__},
    }
