"""Where the plant's palm holds the ball against where the planner's model does (``--ball-offset``).

The paper's sensing passes the ball's measured position into the planner's simulation through the
hand frame unchanged. When the physical hand's palm is not where the model's is (the authors' MJCF
rests the ball 17 mm higher in the hand frame than our model does), every injected position is that
far off: a ball lying on the palm is injected in the air. A lab measures this once, with the ball
placed on its palm and the motion capture running, and corrects for it. This module is that
measurement and the correction; it is opt-in, so the mismatch can still be measured without it.

The offset is in the palm frame (the ``ball_target`` site's, the hand frame on a fixed mount) and is
added to every tracked position before it is written into the planner's simulation.
"""

from __future__ import annotations

import numpy as np

from dexmpc.models.scene import Scene
from dexmpc.plants.base import Plant
from dexmpc.sensing.markers import MARKER_RADIUS
from dexmpc.sensing.tracker import BallTracker, TrackerConfig

OFFSET_LIMIT_M = 0.05  # a larger offset is a mistake in the numbers, not a hand
MEASURE_PLACEMENTS = 10  # the ball is placed on the palm this many times (random +-3 mm each)
MEASURE_WINDOW_S = 0.02  # marker frames this soon after a placement, before the ball moves
MEASURE_STEP_S = 0.01  # the plant is advanced this far at a time while the frames arrive
MEASURE_MAX_STEPS = 100  # 1 s: frames later than that (latency) mean the capture is not working


class OffsetUnmeasurable(RuntimeError):
    """The plant gave no marker fit of the ball placed on its palm."""


def measure_ball_offset(
    plant: Plant,
    scene: Scene,
    tracker: TrackerConfig | None = None,
    *,
    seed: int = 0,
    placements: int = MEASURE_PLACEMENTS,
    window_s: float = MEASURE_WINDOW_S,
) -> np.ndarray:
    """The palm-frame offset (m) that moves the ball tracked on `plant`'s palm onto the planner's
    resting point (`scene`'s), as a lab measures it: the ball placed on the palm `placements` times
    (the plant's reset: hand in its initial pose, ball at rest with a small random offset), the
    sphere fits of the marker frames of the first `window_s` seconds each, averaged. `plant` must
    capture markers and should be a plant of its own (this resets it)."""
    rng = np.random.default_rng(seed)
    radius = scene.options.ball_radius + MARKER_RADIUS
    centres = []
    for placement in range(placements):
        plant.reset(rng)
        start = plant.time
        tracker_now = BallTracker(radius, tracker, seed=seed + placement)
        end = start + window_s + 1e-9
        step = 0
        done = False
        while not done and step < MEASURE_MAX_STEPS:  # until a frame taken after the window arrives
            step += 1
            plant.advance_to(start + step * MEASURE_STEP_S)
            for frame in plant.observe().markers:
                done = done or frame.timestamp > end
                fit = tracker_now.update(frame).fit
                if fit is not None and frame.timestamp <= end:
                    centres.append(fit.centre)
    if not centres:
        raise OffsetUnmeasurable("no marker fit of the ball on the plant's palm: cannot measure --ball-offset")
    return offset_to_rest(scene, np.mean(centres, axis=0))


def offset_to_rest(scene: Scene, measured: np.ndarray) -> np.ndarray:
    """The palm-frame offset (m) from a ball measured at world position `measured`, lying on the
    palm, to where `scene`'s model rests it (the scene's palm at its home pose)."""
    return scene.hand_to_world.T @ (scene.ball_rest_pos - np.asarray(measured, dtype=float))


def check_offset(offset: np.ndarray) -> np.ndarray:
    """`offset` as a float (3,) array; ValueError (one line) when it is not 3 finite numbers within
    OFFSET_LIMIT_M."""
    value = np.asarray(offset, dtype=float)
    if value.shape != (3,) or not np.isfinite(value).all():
        raise ValueError(f"a ball offset is 3 finite numbers x, y, z (got {offset!r})")
    if np.abs(value).max() > OFFSET_LIMIT_M:
        raise ValueError(f"a ball offset of more than {OFFSET_LIMIT_M * 1000:g} mm per axis is not a hand's")
    return value


def offset_mm(offset: np.ndarray) -> list[float]:
    """An offset in mm, rounded to a micrometre, for the run's record."""
    return [round(float(v) * 1000, 3) for v in offset]
