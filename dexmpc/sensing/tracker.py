"""The ball tracker: marker cloud -> ball centre (RANSAC sphere fit with the known radius, then a
Gauss-Newton refinement on the inliers) -> position and velocity (a constant-velocity Kalman
filter, ballistic when given gravity).

Minimal sets are 3 points: with the radius known, the sphere through 3 points has its centre on
the axis of their circumcircle, at +-sqrt(R^2 - rho^2) from the circumcentre, so each triple gives
two hypotheses. All hypotheses are scored at once (MSAC: truncated squared distance to the
sphere), so a frame costs a few array operations, not a loop over points or hypotheses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dexmpc.sensing.markers import Direction, MarkerFrame

# a noisy triple's circumradius may exceed R a little; up to this factor its centre is the circumcentre
CIRCUMRADIUS_SLACK = 1.05


class TrackerConfig(BaseModel):
    """RANSAC, refinement and filter settings. Distances in metres, times in seconds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    hypotheses: int = Field(128, ge=1, le=100_000)  # triples drawn per frame (two centres each)
    inlier_threshold_m: float = Field(0.003, gt=0.0, le=0.1)  # |distance to the sphere| for an inlier
    min_inliers: int = Field(4, ge=3)  # fewer: no fit this frame
    refine_iterations: int = Field(10, ge=0, le=100)  # Gauss-Newton steps (stops early on convergence)
    # Kalman filter: white-acceleration process noise (std of the acceleration the model leaves out),
    # the fitted centre's noise, and the velocity's prior std when a track starts
    accel_std_mps2: float = Field(10.0, gt=0.0)
    measurement_std_m: float = Field(0.0005, gt=0.0)
    initial_speed_std_mps: float = Field(3.0, gt=0.0)
    gravity: Direction = (0.0, 0.0, 0.0)  # (0, 0, -9.81) for a ball in free flight
    reset_after_s: float = Field(0.25, gt=0.0)  # a fit after a longer gap starts a new track
    # A fit farther than gate_m from the track's prediction is held back (the filter predicts on):
    # with few real markers in view a sphere through ghost points fits now and then. confirm_fits
    # held-back fits in a row, each within gate_m of the one before, are the ball itself (struck,
    # or the track had started on a ghost): they start a new track. None: every fit is taken.
    gate_m: float | None = Field(0.05, gt=0.0, le=1.0)
    confirm_fits: int = Field(2, ge=1, le=100)


@dataclass(frozen=True)
class SphereFit:
    centre: np.ndarray  # (3,)
    inliers: np.ndarray  # (N,) bool mask over the frame's points
    rms_m: float  # RMS distance of the inliers to the sphere


@dataclass(frozen=True)
class TrackEstimate:
    """The tracker's answer at `time`. `stale`: the latest frame gave no fit the filter took (none,
    or one held back by the gate), so position and velocity are a prediction from the last fit,
    `age_s` old (0 when the latest frame fitted; inf and no position before the first fit)."""

    time: float
    position: np.ndarray | None
    velocity: np.ndarray | None
    stale: bool
    age_s: float
    fit: SphereFit | None = None  # this frame's sphere fit (update() only)
    held_back: bool = False  # this frame's fit was far from the track, and the filter left it out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (H, 3) arrays (np.cross's axis handling costs more than the product)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _rowdot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def sphere_centres_from_triples(triples: np.ndarray, radius: float) -> np.ndarray:
    """Centres of the spheres of `radius` through each triple of points, (H, 3, 3) -> (2H, 3); rows of
    NaN where there is none (collinear points, or a circumcircle wider than the sphere)."""
    a, b, c = triples[:, 0], triples[:, 1], triples[:, 2]
    u, v = b - a, c - a
    w = _cross(u, v)
    ww = _rowdot(w, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        # circumcentre - a = (|u|^2 (v x w) + |v|^2 (w x u)) / (2 |w|^2)
        offset = (_rowdot(u, u)[:, None] * _cross(v, w) + _rowdot(v, v)[:, None] * _cross(w, u)) / (2.0 * ww[:, None])
        rho2 = _rowdot(offset, offset)
        normal = w / np.sqrt(ww)[:, None]
    valid = (ww > 1e-18) & (rho2 <= (CIRCUMRADIUS_SLACK * radius) ** 2)
    height = np.sqrt(np.clip(radius * radius - rho2, 0.0, None))[:, None]
    circumcentre = a + offset
    centres = np.concatenate([circumcentre + height * normal, circumcentre - height * normal])
    centres[~np.concatenate([valid, valid])] = np.nan
    return centres


def refine_centre(points: np.ndarray, centre: np.ndarray, radius: float, iterations: int = 10) -> np.ndarray:
    """Least-squares centre of a sphere of known `radius` through `points` (N, 3), by Gauss-Newton
    from `centre`: minimises sum (|p - c| - R)^2."""
    c = np.asarray(centre, dtype=float).copy()
    for _ in range(iterations):
        diff = points - c
        dist = np.sqrt(_rowdot(diff, diff))
        if np.any(dist == 0.0):
            break
        jacobian = -diff / dist[:, None]
        try:  # normal equations: J^T J is 3x3 and well conditioned for points spread on a cap
            step = np.linalg.solve(jacobian.T @ jacobian, jacobian.T @ (radius - dist))
        except np.linalg.LinAlgError:  # all points on one line through c
            break
        c += step
        if float(step @ step) < 1e-20:  # 1e-10 m
            break
    return c


def distinct_triples(n: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` uniformly drawn triples of distinct indices in [0, n), (count, 3); n >= 3."""
    first = rng.integers(0, n, count)
    second = rng.integers(0, n - 1, count)
    second += second >= first
    low, high = np.minimum(first, second), np.maximum(first, second)
    third = rng.integers(0, n - 2, count)
    third += third >= low
    third += third >= high
    return np.stack([first, second, third], axis=1)


def fit_sphere(points: np.ndarray, radius: float, config: TrackerConfig, rng: np.random.Generator) -> SphereFit | None:
    """RANSAC fit of a sphere of known `radius` to `points` (N, 3), refined on its inliers; None when
    fewer than config.min_inliers points lie on the best sphere."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    n = len(points)
    if n < max(3, config.min_inliers):
        return None
    centres = sphere_centres_from_triples(points[distinct_triples(n, config.hypotheses, rng)], radius)
    centres = centres[~np.isnan(centres[:, 0])]
    if len(centres) == 0:
        return None
    threshold2 = config.inlier_threshold_m**2
    # |p - c|^2 = |p|^2 + |c|^2 - 2 p.c: one (hypotheses, 3) x (3, N) product instead of a (hypotheses, N, 3) array
    square = _rowdot(centres, centres)[:, None] + _rowdot(points, points)[None, :] - 2.0 * centres @ points.T
    dist = np.sqrt(np.clip(square, 0.0, None)) - radius  # (hypotheses, N)
    cost = np.minimum(dist * dist, threshold2).sum(axis=1)
    centre = centres[int(np.argmin(cost))]
    # refine, re-select the inliers about the refined centre, refine again
    for _ in range(2):
        inliers = np.abs(np.linalg.norm(points - centre, axis=1) - radius) < config.inlier_threshold_m
        if int(inliers.sum()) < config.min_inliers:
            return None
        centre = refine_centre(points[inliers], centre, radius, config.refine_iterations)
    residual = np.linalg.norm(points - centre, axis=1) - radius
    inliers = np.abs(residual) < config.inlier_threshold_m
    if int(inliers.sum()) < config.min_inliers:
        return None
    return SphereFit(centre, inliers, float(np.sqrt(np.mean(residual[inliers] ** 2))))


class BallTracker:
    """Feed it MarkerFrames in time order with `update`; ask `estimate_at(t)` for the ball's state at
    any later time (e.g. the planner's 30 Hz ticks, which also covers the capture latency).

    `radius` is the sphere the marker centres lie on: ball radius + marker radius."""

    def __init__(self, radius: float, config: TrackerConfig | None = None, *, seed: int = 0) -> None:
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be a finite number > 0 (got {radius})")
        self.radius = float(radius)
        self.config = config or TrackerConfig()
        self.rng = np.random.default_rng(seed)
        self._gravity = np.array(self.config.gravity, dtype=float)
        self._state: np.ndarray | None = None  # (2, 3): position row, velocity row
        self._cov = np.zeros((2, 2))  # the same for every axis (same model and noise on each)
        self._time = -math.inf  # time of the filter state
        self._last_fit_time = -math.inf
        self._stale = True
        self._held: list[np.ndarray] = []  # the fits held back in a row, oldest first
        self.held_back = 0  # fits held back so far

    # --- filter -------------------------------------------------------------------------------

    def _predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        dt = t - self._time
        state = self._state.copy()
        state[0] += dt * state[1] + 0.5 * dt * dt * self._gravity
        state[1] += dt * self._gravity
        transition = np.array([[1.0, dt], [0.0, 1.0]])
        q = self.config.accel_std_mps2**2
        noise = q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        return state, transition @ self._cov @ transition.T + noise

    def _correct(self, t: float, centre: np.ndarray) -> None:
        cfg = self.config
        if self._state is None or t - self._last_fit_time > cfg.reset_after_s:
            self._state = np.stack([centre, np.zeros(3)])
            self._cov = np.diag([cfg.measurement_std_m**2, cfg.initial_speed_std_mps**2])
            return
        state, cov = self._predicted(t)
        gain = cov[:, 0] / (cov[0, 0] + cfg.measurement_std_m**2)  # (2,): position then velocity
        self._state = state + gain[:, None] * (centre - state[0])[None, :]
        self._cov = cov - np.outer(gain, cov[0])

    # --- public -------------------------------------------------------------------------------

    def update(self, frame: MarkerFrame) -> TrackEstimate:
        """Fit this frame and fold the centre into the filter; the estimate at the frame's capture time."""
        t = float(frame.timestamp)
        if t < self._time:
            raise ValueError(f"frame {frame.frame} at {t:g} s is older than the tracker's state ({self._time:g} s)")
        fit = fit_sphere(frame.points, self.radius, self.config, self.rng)
        taken = fit is not None and self._passes_gate(t, fit.centre)
        if taken:
            self._correct(t, fit.centre)
            self._time = self._last_fit_time = t
        self._stale = not taken
        return self._estimate(t, fit, held_back=fit is not None and not taken)

    def _passes_gate(self, t: float, centre: np.ndarray) -> bool:
        """Whether the filter takes this fit (TrackerConfig.gate_m); a fit that starts a new track
        passes, with the old track dropped."""
        cfg = self.config
        if cfg.gate_m is None or self._state is None or t - self._last_fit_time > cfg.reset_after_s:
            self._held.clear()
            return True
        if np.linalg.norm(centre - self._predicted(t)[0][0]) <= cfg.gate_m:
            self._held.clear()
            return True
        if self._held and np.linalg.norm(centre - self._held[-1]) > cfg.gate_m:
            self._held.clear()  # not the same thing as the fits held back before it
        self._held.append(centre)
        if len(self._held) >= cfg.confirm_fits:
            self._held.clear()
            self._state = None  # _correct starts a new track at this fit
            return True
        self.held_back += 1
        return False

    def estimate_at(self, t: float) -> TrackEstimate:
        """The filter's state predicted to time `t` (not before the last frame); the filter is not changed."""
        if t < self._time:
            raise ValueError(f"cannot estimate at {t:g} s, before the tracker's state ({self._time:g} s)")
        return self._estimate(float(t), None)

    def _estimate(self, t: float, fit: SphereFit | None, held_back: bool = False) -> TrackEstimate:
        if self._state is None:
            return TrackEstimate(t, None, None, True, math.inf, fit, held_back)
        state, _ = self._predicted(t)
        return TrackEstimate(t, state[0], state[1], self._stale, t - self._last_fit_time, fit, held_back)
