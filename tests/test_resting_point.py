"""The ball's resting point: placed there, the ball touches the hand without sinking into it.

MuJoCo collides meshes by their convex hulls, so the resting point must come from the collider, not
from the mesh triangles (the official model's palm hull lies about 13 mm above its triangles).
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from dexmpc.models.p0_params import HandParams
from dexmpc.models.scene import Scene, SceneOptions, build_scene

PENETRATION_ALLOWED = 0.001  # m: a contact may be this deep at the resting point, no deeper
TOUCH_WITHIN = 0.002  # m: the ball rests this close to the hand (the scene lifts it by 1 mm)
SCENES = ("ours", "ours_arm", "ours_calibrated", "official", "official_arm")
# a palm as a calibration from tracked-ball logs may place it (docs/calibration.md): higher, tilted, rolled
CALIBRATED = HandParams(
    palm_tilt_deg=21.6, palm_roll_deg=-6.0, palm_z_offset=0.0147, knuckle_x_offset=0.0157, knuckle_z_offset=-0.0026
)


@pytest.fixture(scope="module", params=SCENES)
def scene(request: pytest.FixtureRequest) -> Scene:
    name = request.param
    options = {"arm": name.endswith("_arm"), "hand_params": CALIBRATED if name.endswith("_calibrated") else None}
    if name.startswith("official"):
        # skips (tests/conftest.py) when ../shared does not have the MJCF
        path: Path = request.getfixturevalue("official_model_path")
        options.update(hand="official", model_path=str(path))
    return build_scene(SceneOptions(**options))


def _at_rest(scene: Scene) -> mujoco.MjData:
    data = mujoco.MjData(scene.model)
    scene.reset(data)  # places the ball at the resting point, then mj_forward
    return data


def _hand_geoms(model: mujoco.MjModel) -> list[int]:
    """Geoms of the hand: bodies below the ball target's body (the hand's root), the ball excluded."""
    root = int(model.site_bodyid[model.site("ball_target").id])
    below = {root}
    for body in range(root + 1, model.nbody):  # a parent's id is always lower than its child's
        if model.body_parentid[body] in below:
            below.add(body)
    ball = model.geom("ball").id
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] in below and g != ball]


def test_ball_at_resting_point_is_not_in_penetration(scene: Scene):
    data = _at_rest(scene)
    ball = scene.model.geom("ball").id
    depths = [data.contact[i].dist for i in range(data.ncon) if ball in data.contact[i].geom]
    assert min(depths, default=0.0) >= -PENETRATION_ALLOWED


def test_ball_at_resting_point_touches_the_hand(scene: Scene):
    data = _at_rest(scene)
    model = scene.model
    ball = model.geom("ball").id
    gaps = [mujoco.mj_geomDistance(model, data, ball, g, 0.1, None) for g in _hand_geoms(model)]
    assert min(gaps) <= TOUCH_WITHIN


def test_ball_at_resting_point_stays_put(scene: Scene):
    """Dropped from there, the ball neither sinks into nor bounces off the hand in its first step."""
    data = _at_rest(scene)
    start = data.qpos[scene.ball_qpos][:3].copy()
    mujoco.mj_step(scene.model, data)
    assert np.linalg.norm(data.qpos[scene.ball_qpos][:3] - start) < 0.002
