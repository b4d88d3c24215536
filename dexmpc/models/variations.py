"""Physical and geometric variations of a compiled scene model, by name, with validated ranges.

One table (`PARAMETERS`) says what each name changes; `vary_model` applies values to a copy of a
model, `ModelVariants` keeps R such copies drawn from ranges (the planner's randomized rollouts),
and the perturbed twin plant (dexmpc/plants/twin.py) scales its model with the same code.

Factors multiply the model's value; offsets add to it. The geometric ones act on our hand model's
palm box (the geom ``palm`` on the hand's root body, whose frame is the hand frame), about the
palm-surface point under the ball's target site (``ball_target``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import mujoco
import numpy as np

from dexmpc.cost.weights import ConfigError


@dataclass(frozen=True)
class Parameter:
    kind: Literal["factor", "offset", "steps"]
    description: str
    limits: tuple[float, float]  # what a value may be; beyond them it is a typo, not a hand


PARAMETERS: dict[str, Parameter] = {
    "friction": Parameter("factor", "sliding friction of every geom (ball and hand)", (0.1, 10.0)),
    "ball_mass": Parameter("factor", "the ball's mass and inertia", (0.1, 10.0)),
    "ball_radius": Parameter("factor", "the ball's radius (its inertia with it)", (0.5, 2.0)),
    "kp": Parameter("factor", "the position actuators' stiffness (gain and bias together)", (0.1, 10.0)),
    "damping": Parameter("factor", "every hand joint's damping", (0.1, 10.0)),
    "armature": Parameter("factor", "every hand joint's armature (reflected rotor inertia)", (0.1, 10.0)),
    "frictionloss": Parameter("factor", "every hand joint's dry friction", (0.1, 10.0)),
    "palm_tilt_deg": Parameter(
        "offset", "the palm surface turned about the hand's y axis under the ball's target; + lowers its finger end",
        (-45.0, 45.0),
    ),
    "palm_roll_deg": Parameter(
        "offset", "the palm surface turned about the hand's x axis under the ball's target; + raises its pinky side",
        (-45.0, 45.0),
    ),
    "palm_height_mm": Parameter("offset", "the palm surface moved along the palm normal", (-20.0, 20.0)),
    "knuckle_height_mm": Parameter(
        "offset", "the knuckle strip and the four fingers' bases moved along the palm normal", (-40.0, 40.0)
    ),
    "knuckle_offset_mm": Parameter(
        "offset", "the knuckle strip and the four fingers' bases moved toward the fingertips (+x)", (-40.0, 40.0)
    ),
    "knuckle_lateral_mm": Parameter(
        "offset", "the knuckle strip and the four fingers' bases moved across the palm, toward the pinky (+y)",
        (-20.0, 20.0),
    ),
    "thumb_height_mm": Parameter("offset", "the thumb's base moved along the palm normal", (-20.0, 20.0)),
    "delay_steps": Parameter("steps", "commands reach the actuators this many physics steps late", (0, 5)),
}
# the hand-frame axis each knuckle offset moves the strip and the finger bases along
_KNUCKLE_AXES = {"knuckle_offset_mm": 0, "knuckle_lateral_mm": 1, "knuckle_height_mm": 2}
MODEL_PARAMETERS = tuple(name for name, p in PARAMETERS.items() if p.kind != "steps")

# the arrays any parameter writes: restored from the base model before a variant is applied
_TOUCHED = (
    "geom_friction",
    "geom_size",
    "geom_rbound",
    "geom_aabb",
    "geom_pos",
    "geom_quat",
    "body_mass",
    "body_pos",
    "body_inertia",
    "actuator_gainprm",
    "actuator_biasprm",
    "dof_damping",
    "dof_armature",
    "dof_frictionloss",
)


def _number(name: str, value: object) -> float:
    if isinstance(value, bool):
        raise ConfigError(f"{name}={value!r} is not a number")
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"{name}={value!r} is not a number") from None
    if not math.isfinite(number):
        raise ConfigError(f"{name}={value!r} is not a finite number")
    return number


def check_value(name: str, value: object) -> float:
    """`value` of parameter `name` as a float, within its limits; ConfigError (one line) otherwise."""
    if name not in PARAMETERS:
        raise ConfigError(f"unknown parameter {name!r}; choose from {', '.join(PARAMETERS)}")
    number = _number(name, value)
    low, high = PARAMETERS[name].limits
    if not low <= number <= high:
        raise ConfigError(f"{name}={value} must be from {low:g} to {high:g}")
    if PARAMETERS[name].kind == "steps" and number != int(number):
        raise ConfigError(f"{name}={value} must be a whole number of steps")
    return number


def check_ranges(ranges: Mapping[str, Any]) -> dict[str, tuple[float, float]]:
    """{name: (low, high)} validated: known names, numbers within the limits, low <= high."""
    out: dict[str, tuple[float, float]] = {}
    for name, bounds in ranges.items():
        if isinstance(bounds, str) or not hasattr(bounds, "__len__") or len(bounds) != 2:
            raise ConfigError(f"{name} needs a range [low, high] (got {bounds!r})")
        low, high = check_value(name, bounds[0]), check_value(name, bounds[1])
        if low > high:
            raise ConfigError(f"{name}: the range [{low:g}, {high:g}] is inverted (low above high)")
        out[name] = (low, high)
    return out


def parse_ranges(text: str) -> dict[str, tuple[float, float]]:
    """``"friction=0.6:1.4,delay_steps=0:2"`` -> {name: (low, high)}; a single value is a fixed one."""
    ranges: dict[str, tuple[str, str]] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        name, sep, value = part.partition("=")
        if not sep:
            raise ConfigError(f"variation {part!r} is not NAME=LOW:HIGH (e.g. friction=0.6:1.4)")
        name = name.strip()
        if name in ranges:
            raise ConfigError(f"variation {name!r} given twice")
        low, _, high = value.partition(":")
        ranges[name] = (low.strip(), (high or low).strip())
    if not ranges:
        raise ConfigError("no variation given (e.g. --vary friction=0.6:1.4,palm_tilt_deg=0:30)")
    return check_ranges(ranges)


def nominal_value(name: str) -> float:
    return 1.0 if PARAMETERS[name].kind == "factor" else 0.0


def _palm(model: mujoco.MjModel, base: mujoco.MjModel) -> tuple[int, np.ndarray]:
    """The palm geom and the palm-surface point under the ball's target (its body's frame)."""
    try:
        palm = model.geom("palm").id
        site = model.site("ball_target").id
    except KeyError:
        raise ConfigError("palm variations need our hand model (a 'palm' box geom and a 'ball_target' site)") from None
    if model.site_bodyid[site] != model.geom_bodyid[palm] or model.geom_type[palm] != mujoco.mjtGeom.mjGEOM_BOX:
        raise ConfigError("palm variations need our hand model (the palm box and the ball's target on one body)")
    centre = base.site_pos[site].copy()
    centre[2] = base.geom_pos[palm, 2] + base.geom_size[palm, 2]
    return palm, centre


_PALM_TURN_AXES = {"palm_tilt_deg": np.array([0.0, 1.0, 0.0]), "palm_roll_deg": np.array([1.0, 0.0, 0.0])}


def _turn_palm(model: mujoco.MjModel, base: mujoco.MjModel, axis: np.ndarray, degrees: float) -> None:
    """The palm geom turned about `axis` (its body's frame) through the surface point under the target."""
    palm, centre = _palm(model, base)
    turn = np.empty(4)
    mujoco.mju_axisAngle2Quat(turn, axis, math.radians(degrees))
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, turn)
    model.geom_pos[palm] = centre + rotation.reshape(3, 3) @ (model.geom_pos[palm] - centre)
    quat = np.empty(4)
    mujoco.mju_mulQuat(quat, turn, model.geom_quat[palm].copy())
    model.geom_quat[palm] = quat


def _knuckles(model: mujoco.MjModel) -> tuple[int, np.ndarray]:
    """The knuckle strip geom and the four long fingers' base bodies (children of the palm's body)."""
    palm, _ = _palm(model, model)
    try:
        strip = model.geom("knuckles").id
    except KeyError:
        raise ConfigError("knuckle variations need our hand model (a 'knuckles' geom)") from None
    parent = model.geom_bodyid[palm]
    names = {i: model.body(i).name for i in range(model.nbody) if model.body_parentid[i] == parent}
    bases = [i for i, name in names.items() if name.endswith("_base") and name != "thumb_base"]
    return strip, np.array(bases, dtype=int)


def _thumb(model: mujoco.MjModel) -> int:
    try:
        return model.body("thumb_base").id
    except KeyError:
        raise ConfigError("thumb variations need our hand model (a 'thumb_base' body)") from None


def vary_model(model: mujoco.MjModel, values: Mapping[str, float], base: mujoco.MjModel | None = None) -> None:
    """Set `model` to `base` (default: itself as it is) with `values` applied (see PARAMETERS;
    `delay_steps` is not a model property and is ignored here). `model` and `base` must be the
    same model's copies."""
    if base is not None:
        for name in _TOUCHED:
            getattr(model, name)[:] = getattr(base, name)
    else:
        base = copy.copy(model) if any(k.startswith("palm_") for k in values) else model
    ball = model.body("ball").id
    hand_dofs = np.flatnonzero(model.dof_bodyid != ball)
    for name in [n for n in PARAMETERS if n in values]:  # one order (the table's), whatever the mapping's
        value = values[name]
        if name == "friction":
            model.geom_friction[:, 0] *= value
        elif name == "ball_mass":
            model.body_mass[ball] *= value
            model.body_inertia[ball] *= value
        elif name == "ball_radius":
            geoms = np.flatnonzero(model.geom_bodyid == ball)
            model.geom_size[geoms] *= value
            model.geom_rbound[geoms] *= value
            model.geom_aabb[geoms] *= value
            model.body_inertia[ball] *= value**2
        elif name == "kp":
            position = model.actuator_biasprm[:, 1] != 0  # position servos: bias -kp q
            model.actuator_gainprm[position, 0] *= value
            model.actuator_biasprm[position, 1] *= value
        elif name == "damping":
            model.dof_damping[hand_dofs] *= value
        elif name == "armature":
            model.dof_armature[hand_dofs] *= value
        elif name == "frictionloss":
            model.dof_frictionloss[hand_dofs] *= value
        elif name in _PALM_TURN_AXES and value != 0.0:
            _turn_palm(model, base, _PALM_TURN_AXES[name], value)
        elif name == "palm_height_mm" and value != 0.0:
            palm, _ = _palm(model, base)
            model.geom_pos[palm, 2] += 1e-3 * value
        elif name in _KNUCKLE_AXES and value != 0.0:
            strip, bases = _knuckles(model)
            axis = _KNUCKLE_AXES[name]
            model.geom_pos[strip, axis] += 1e-3 * value
            model.body_pos[bases, axis] += 1e-3 * value
        elif name == "thumb_height_mm" and value != 0.0:
            model.body_pos[_thumb(model), 2] += 1e-3 * value


class ModelVariants:
    """`count` copies of `model`, their parameters drawn uniformly from `ranges` by `draw` (variant
    0 keeps the nominal values when `include_nominal`), with each variant's control delay in steps."""

    def __init__(
        self,
        model: mujoco.MjModel,
        ranges: Mapping[str, tuple[float, float]],
        count: int,
        seed: int = 0,
        include_nominal: bool = True,
    ) -> None:
        if count < 1:
            raise ConfigError(f"the number of model variants must be at least 1 (got {count})")
        self.base = model
        self.ranges = check_ranges(ranges)
        self.include_nominal = include_nominal
        # a model without our palm fails here, not in the first rollout
        if any(name.startswith("palm_") for name in self.ranges):
            _palm(model, model)
        if any(name.startswith("knuckle_") for name in self.ranges):
            _knuckles(model)
        if "thumb_height_mm" in self.ranges:
            _thumb(model)
        self.rng = np.random.default_rng(seed)
        self.models = [copy.copy(model) for _ in range(count)]
        self.delays = np.zeros(count, dtype=int)
        self.values: list[dict[str, float]] = []
        self.draw()

    def __len__(self) -> int:
        return len(self.models)

    def draw(self) -> None:
        """New values for every variant (the nominal one excepted)."""
        self.values = []
        for i, variant in enumerate(self.models):
            if i == 0 and self.include_nominal:
                values = {name: nominal_value(name) for name in self.ranges}
            else:
                values = {}
                for name, (low, high) in self.ranges.items():
                    if PARAMETERS[name].kind == "steps":
                        values[name] = float(self.rng.integers(int(low), int(high) + 1))
                    else:
                        values[name] = float(self.rng.uniform(low, high))
            vary_model(variant, values, self.base)
            self.delays[i] = int(values.get("delay_steps", 0))
            self.values.append(values)


__all__ = ["MODEL_PARAMETERS", "PARAMETERS", "ModelVariants", "check_ranges", "parse_ranges", "vary_model"]
