"""Synthetic motion capture of the ball: 28 reflective markers evenly spread over its surface, seen
by cameras with per-marker noise, occlusion, dropouts, ghost points and latency.

The marker centres sit on a sphere of radius ball radius + marker radius (a marker is a bead glued
on the surface); that is the sphere a tracker fits. Everything random is drawn from one seeded
numpy Generator, so a capture is reproducible for a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from dexmpc.models.scene import BALL_RADIUS

MARKER_COUNT = 28  # the paper's ball
MARKER_RADIUS = 0.0032  # 6.4 mm diameter markers

UnitFloat = Annotated[float, Field(ge=0.0, lt=1.0)]
Direction = tuple[float, float, float]


def fibonacci_sphere(count: int, radius: float) -> np.ndarray:
    """`count` points evenly spread on a sphere of `radius` about the origin, (count, 3): the golden
    angle spiral, equal-area bands in z."""
    if count < 1 or not radius > 0:
        raise ValueError(f"need count >= 1 and radius > 0 (got {count}, {radius})")
    k = np.arange(count) + 0.5
    z = 1.0 - 2.0 * k / count
    ring = np.sqrt(1.0 - z * z)
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return radius * np.stack([ring * np.cos(phi), ring * np.sin(phi), z], axis=1)


def marker_layout(
    count: int = MARKER_COUNT, ball_radius: float = BALL_RADIUS, marker_radius: float = MARKER_RADIUS
) -> np.ndarray:
    """Marker centres in the ball frame, (count, 3), on the sphere of radius ball_radius + marker_radius."""
    return fibonacci_sphere(count, ball_radius + marker_radius)


def _unit(direction: Direction) -> Direction:
    norm = math.sqrt(sum(c * c for c in direction))
    if not math.isfinite(norm) or norm == 0.0:
        raise ValueError("a direction must be a finite, non-zero vector")
    return (direction[0] / norm, direction[1] / norm, direction[2] / norm)


class MarkerNoise(BaseModel):
    """What stands between the markers and the tracker. Distances in metres, times in seconds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # per-marker, per-axis Gaussian position noise
    noise_std_m: float = Field(0.0005, ge=0.0, le=0.05)
    # Occluder: the spherical cap of markers facing `occluder_direction` (world frame; default the
    # palm below the ball) covering this fraction of the ball's surface is hidden. A cap whose
    # normals n satisfy n . d > 1 - 2 f has area fraction f.
    occluded_fraction: UnitFloat = 0.5
    occluder_direction: Direction = (0.0, 0.0, -1.0)
    # Unit vectors from the ball towards the cameras; a marker is seen only when it faces at least
    # one of them (n . c > 0). None: cameras all round (no self-occlusion beyond the occluder).
    camera_directions: tuple[Direction, ...] | None = None
    # each visible marker independently lost in a frame with this probability
    dropout_probability: UnitFloat = 0.05
    # ghost points (reflections), uniform in a cube of this half-width about the ball's centre,
    # making up this fraction of the points returned
    outlier_fraction: UnitFloat = 0.3
    outlier_box_half_width_m: float = Field(0.1, gt=0.0, le=10.0)
    # a frame captured at time t arrives at t + latency_s
    latency_s: float = Field(0.0, ge=0.0, le=1.0)

    @field_validator("occluder_direction")
    @classmethod
    def _occluder_unit(cls, value: Direction) -> Direction:
        return _unit(value)

    @field_validator("camera_directions")
    @classmethod
    def _cameras_unit(cls, value: tuple[Direction, ...] | None) -> tuple[Direction, ...] | None:
        if value is not None and not value:
            raise ValueError("give at least one camera direction, or None for cameras all round")
        return None if value is None else tuple(_unit(c) for c in value)


@dataclass(frozen=True)
class MarkerFrame:
    """One motion-capture frame: the points seen (markers and ghosts, shuffled, unlabelled)."""

    points: np.ndarray  # (N, 3) world frame, metres
    frame: int  # frame number, from 0
    timestamp: float  # capture time, s
    arrival_time: float  # when the frame reaches the tracker (timestamp + latency), s


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a (w, x, y, z) quaternion, normalised first."""
    q = np.asarray(quat, dtype=float).reshape(4)
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or norm == 0.0:
        raise ValueError(f"not a rotation quaternion: {q.tolist()}")
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, q / norm)
    return mat.reshape(3, 3)


class MarkerCapture:
    """Makes MarkerFrames of the ball: `capture(t, centre, quat)` -> the frame a motion-capture
    system would deliver for the ball at that pose. Frame numbers count the calls."""

    def __init__(
        self,
        noise: MarkerNoise | None = None,
        *,
        ball_radius: float = BALL_RADIUS,
        marker_radius: float = MARKER_RADIUS,
        count: int = MARKER_COUNT,
        seed: int = 0,
    ) -> None:
        self.noise = noise or MarkerNoise()
        self.layout = marker_layout(count, ball_radius, marker_radius)
        self.normals = self.layout / np.linalg.norm(self.layout, axis=1, keepdims=True)
        self.marker_sphere_radius = ball_radius + marker_radius
        self.rng = np.random.default_rng(seed)
        self.frame = 0
        self._cameras = None if self.noise.camera_directions is None else np.array(self.noise.camera_directions)

    def visible(self, quat: np.ndarray) -> np.ndarray:
        """Mask (count,) of the markers neither occluded nor facing away from every camera (no dropouts)."""
        normals = self.normals @ quat_to_matrix(quat).T
        cap = 1.0 - 2.0 * self.noise.occluded_fraction
        seen = normals @ np.array(self.noise.occluder_direction) <= cap
        if self._cameras is not None:
            seen &= (normals @ self._cameras.T > 0.0).any(axis=1)
        return seen

    def capture(self, t: float, centre: np.ndarray, quat: np.ndarray) -> MarkerFrame:
        noise = self.noise
        centre = np.asarray(centre, dtype=float).reshape(3)
        rotation = quat_to_matrix(quat)
        markers = centre + self.layout @ rotation.T
        keep = self.visible(quat) & (self.rng.random(len(markers)) >= noise.dropout_probability)
        seen = markers[keep] + self.rng.normal(0.0, noise.noise_std_m, (int(keep.sum()), 3))
        # ghosts: fraction f of the returned points, so n_ghost = n_seen * f / (1 - f)
        ghosts = round(len(seen) * noise.outlier_fraction / (1.0 - noise.outlier_fraction))
        half = noise.outlier_box_half_width_m
        points = np.concatenate([seen, centre + self.rng.uniform(-half, half, (ghosts, 3))])
        points = points[self.rng.permutation(len(points))]  # unlabelled: no order gives markers away
        frame = MarkerFrame(points, self.frame, float(t), float(t) + noise.latency_s)
        self.frame += 1
        return frame
