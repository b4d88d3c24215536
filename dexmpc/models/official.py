"""Loader for the authors' MJCF of the Faive Hand P0 (srl-ethz/faive_gym_oss, Apache-2.0).

The project does not ship that model; users who have it pass its path. It is rotated into the hand
frame of `dexmpc.models.p0_params` (its own frame has the fingers along +y and the palm facing -z)
and its actuators are renamed to the canonical names, so every task runs on it unchanged.
"""

from __future__ import annotations

import re
from pathlib import Path

import mujoco
import numpy as np

from dexmpc.models.hand_spec import HandSpec
from dexmpc.models.p0_params import ACTUATOR_NAMES

OFFICIAL_ACTUATORS: dict[str, str] = {
    "root2thumb_base": "thumb_cmc",
    "thumb_base2pp": "thumb_mcp",
    "thumb_pp2mp": "thumb_pip",
    "root2index_pp": "index_mcp",
    "index_pp2mp": "index_pip",
    "root2middle_pp": "middle_mcp",
    "middle_pp2mp": "middle_pip",
    "root2ring_pp": "ring_mcp",
    "ring_pp2mp": "ring_pip",
    "root2pinky_pp": "pinky_mcp",
    "pinky_pp2mp": "pinky_pip",
}

# Rotation taking the official frame (fingers +y, palm normal -z) to the hand frame
# (fingers +x, palm normal +z): official x -> hand y, official y -> hand x, official z -> hand -z.
OFFICIAL_TO_HAND = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

# Where on the palm the ball rests, in the hand frame (x, y); the height is found by lowering a
# ball-sized sphere onto the hand with MuJoCo's own collision (see _palm_height).
PALM_CENTER_XY = (0.065, -0.005)
PROBE_START_Z = 0.3  # the probe starts this high above the hand frame's origin, clear of the hand
PROBE_TOLERANCE = 1e-6  # m: the probe stops this close to the hand
PROBE_MAX_STEPS = 200
DEFAULT_BALL_RADIUS = 0.0325  # the scene's ball (scene.BALL_RADIUS); the scene passes its own


class ModelLoadError(RuntimeError):
    """A model file is missing or unreadable."""


def _inline_includes(path: Path, seen: set[Path] | None = None) -> str:
    """The MJCF text with <include file=.../> replaced by the included documents' bodies."""
    seen = seen or set()
    if path in seen:
        raise ModelLoadError(f"include cycle at {path}")
    seen.add(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ModelLoadError(f"cannot read model file {path}: {exc.strerror or exc}") from exc

    def replace(match: re.Match[str]) -> str:
        inner = _inline_includes(path.parent / match.group(1), seen)
        body = re.search(r"<mujoco[^>]*>(.*)</mujoco>", inner, re.S)
        if body is None:
            raise ModelLoadError(f"{match.group(1)} is not an MJCF document")
        return body.group(1)

    return re.sub(r'<include\s+file="([^"]+)"\s*/>', replace, text)


def official_hand_spec(path: str | Path, ball_radius: float = DEFAULT_BALL_RADIUS) -> HandSpec:
    """The official P0 MJCF, its root turned into the hand frame; its palm_center is where a ball of
    `ball_radius` resting above PALM_CENTER_XY touches the hand."""
    path = Path(path).expanduser().resolve()
    if not path.is_file():
        raise ModelLoadError(f"official model not found: {path}")
    text = _inline_includes(path)
    # MuJoCo 3/4 rejects <option collision="all"/> (the old default anyway): drop it in memory.
    text = re.sub(r'\s+collision="[^"]*"', "", text)
    try:
        official = mujoco.MjSpec.from_string(text)
    except Exception as exc:  # mujoco raises ValueError with the parser's message
        raise ModelLoadError(f"cannot parse {path}: {str(exc).splitlines()[0]}") from exc
    official.meshdir = str(path.parent)
    _check_hand(official, path)
    for old, new in OFFICIAL_ACTUATORS.items():
        official.actuator(old).name = new
    order = [a.name for a in official.actuators]
    if order != list(ACTUATOR_NAMES):
        expected = ", ".join(ACTUATOR_NAMES)
        raise ModelLoadError(f"unexpected actuators in {path}: {', '.join(order)} (expected {expected})")
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, OFFICIAL_TO_HAND.flatten())
    official.body("root").quat = quat
    palm = np.array([*PALM_CENTER_XY, _palm_height(official, ball_radius)])
    return HandSpec(official, "root", OFFICIAL_TO_HAND.copy(), palm)


def _check_hand(spec: mujoco.MjSpec, path: Path) -> None:
    """ModelLoadError (one line) when the MJCF is not the P0 hand: its "root" body or any of the
    official actuator names missing."""
    if spec.body("root") is None:
        raise ModelLoadError(f"{path} is not the Faive P0 hand: it has no body named 'root'")
    names = {a.name for a in spec.actuators}
    missing = [name for name in OFFICIAL_ACTUATORS if name not in names]
    if missing:
        have = f"{len(names)} actuator(s)" if names else "no actuators"
        raise ModelLoadError(
            f"{path} is not the Faive P0 hand: it has {have}, missing {', '.join(missing)}"
        )


def _palm_height(spec: mujoco.MjSpec, ball_radius: float) -> float:
    """Height (hand z) of the palm surface under PALM_CENTER_XY where a ball of `ball_radius` rests.

    MuJoCo collides a mesh by its convex hull, not by its triangles (a ray cast on the triangles
    finds the palm's hollow, 12.6 mm below the hull), so a ball-sized sphere is lowered onto the hand
    with mj_geomDistance, the collider's own signed distance: each step drops it by its distance to
    the nearest colliding geom, which cannot overshoot since that distance shrinks at most as fast as
    the sphere falls. Returns the touch point's height below the sphere's centre."""
    probe_spec = spec.copy()  # root already turned into the hand frame, not yet tilted
    probe = probe_spec.worldbody.add_body(name="resting_probe", mocap=True)
    probe.add_geom(name="resting_probe", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[ball_radius, 0, 0])
    model = probe_spec.compile()
    data = mujoco.MjData(model)
    probe_geom = model.geom("resting_probe").id
    colliding = [
        g for g in range(model.ngeom) if g != probe_geom and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]
    if not colliding:
        raise ModelLoadError("could not find the palm surface of the official model: no colliding geoms")
    height = PROBE_START_Z
    for _ in range(PROBE_MAX_STEPS):
        data.mocap_pos[0] = [*PALM_CENTER_XY, height]
        mujoco.mj_kinematics(model, data)
        gap = min(mujoco.mj_geomDistance(model, data, probe_geom, g, PROBE_START_Z, None) for g in colliding)
        if gap < 0 and height == PROBE_START_Z:
            raise ModelLoadError("could not find the palm surface of the official model: probe starts inside it")
        if gap < PROBE_TOLERANCE:
            return float(height - ball_radius)
        height -= gap
        if height < -PROBE_START_Z:
            break
    raise ModelLoadError("could not find the palm surface of the official model under the palm centre")
