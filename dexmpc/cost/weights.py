"""Validated cost weights and norm choices, loadable from TOML.

Convention (Eq. 4 of the paper, MuJoCo MPC's): c = sum_i w_i n_i(r_i), the weight outside the norm.
A per-axis weight vector applies component-wise: sum_j w_j n(r_j). For the linear-velocity term a
negative component w_j means "reward velocity along +j": its cost is w_j v_j |v_j|, negative for
v_j > 0 and positive for v_j < 0 (a square would erase the sign the paper's flipping weights carry).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, ValidationError

from dexmpc.cost.norms import NORMS, NORMS_NEEDING_POSITIVE_PARAM


class ConfigError(ValueError):
    """A config or weights file is invalid; the message is one line for the user."""


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


def _non_negative(v: float) -> float:
    _finite(v)
    if v < 0:
        raise ValueError("must be >= 0")
    return v


def _not_bool(v: object) -> object:
    # pydantic would read `true` as 1.0: a weight is a number, never a switch
    if isinstance(v, bool):
        raise ValueError("must be a number, not true/false")
    return v


Finite = Annotated[float, BeforeValidator(_not_bool), AfterValidator(_finite)]
NonNegative = Annotated[float, BeforeValidator(_not_bool), AfterValidator(_non_negative)]

TERM_NAMES: tuple[str, ...] = (
    "in_hand",
    "orientation",
    "linear_velocity",
    "height",
    "flat_hand",
    "hold_ball",
    "faive_actuator",
    "panda_actuator",
    "landing",
)


class Weights(BaseModel):
    """The eight weights of Table II and our Landing term. Vectors are per hand-frame axis (x, y, z)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    in_hand: tuple[NonNegative, NonNegative, NonNegative] = (0.0, 0.0, 0.0)
    orientation: NonNegative = 0.0
    linear_velocity: tuple[Finite, Finite, Finite] = (0.0, 0.0, 0.0)  # negative: reward +v
    height: NonNegative = 0.0
    flat_hand: NonNegative = 0.0
    hold_ball: NonNegative = 0.0
    faive_actuator: NonNegative = 0.0
    panda_actuator: NonNegative = 0.0
    landing: NonNegative = 0.0  # not in the paper: where a ball in flight would come down (cost/residuals.py)

    def weighed_terms(self) -> tuple[str, ...]:
        """The terms with a non-zero weight (any component), in the order of TERM_NAMES."""
        components = {name: getattr(self, name) for name in TERM_NAMES}
        return tuple(name for name, w in components.items() if any(w if isinstance(w, tuple) else (w,)))


class NormChoice(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    param: NonNegative = 0.0

    def model_post_init(self, _context: object) -> None:
        if self.name not in NORMS:
            raise ValueError(f"unknown norm {self.name!r}; choose from {', '.join(NORMS)}")
        if self.name in NORMS_NEEDING_POSITIVE_PARAM and self.param <= 0:
            raise ValueError(f"norm {self.name!r} needs a scale param > 0 (got {self.param:g})")


class CostConfig(BaseModel):
    """Weights plus, per term, the norm (terms not listed keep the task's default norm)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    weights: Weights = Field(default_factory=Weights)
    norms: dict[str, NormChoice] = Field(default_factory=dict)

    def model_post_init(self, _context: object) -> None:
        unknown = set(self.norms) - set(TERM_NAMES)
        if unknown:
            raise ValueError(f"norms for unknown terms: {', '.join(sorted(unknown))}")


def validation_message(exc: ValidationError) -> str:
    """A pydantic error as one line: "where: what; where: what"."""
    parts = []
    for err in exc.errors():
        where = ".".join(str(x) for x in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = f"unknown key (valid: {', '.join(TERM_NAMES)})" if len(err["loc"]) == 2 else "unknown key"
        parts.append(f"{where}: {msg}" if where else msg)
    return "; ".join(parts)


def cost_config_from_dict(data: dict, base: CostConfig | None = None) -> CostConfig:
    """Merge a {weights..., norms: {...}} mapping over `base` (the task defaults) and validate."""
    base = base or CostConfig()
    data = dict(data)
    data.pop("planner", None)  # a weights file's [planner] table is the planner's (dexmpc.runtime.episode)
    norms = data.pop("norms", {})
    weights = data.pop("weights", None)
    if weights is None:  # allow weights at the top level of the file
        weights, data = data, {}
    if data:
        raise ConfigError(f"unknown top-level keys: {', '.join(sorted(data))}")
    try:
        merged_weights = {**base.weights.model_dump(), **weights}
        merged_norms = {**{k: v.model_dump() for k, v in base.norms.items()}, **norms}
        return CostConfig.model_validate({"weights": merged_weights, "norms": merged_norms})
    except ValidationError as exc:
        raise ConfigError(validation_message(exc)) from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc).splitlines()[0]) from None


def read_toml(path: str | Path, what: str) -> dict:
    """A TOML file's table; ConfigError with a one-line message naming `what` the file is for."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8-sig"))  # a BOM (Windows editors) is dropped
    except FileNotFoundError:
        raise ConfigError(f"{what} file not found: {path}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {what} file {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{what} file {path} is not text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} file {path} is not valid TOML: {exc}") from None


def load_cost_config(path: str | Path, base: CostConfig | None = None) -> CostConfig:
    """Read a weights TOML file (see README) over the task's defaults."""
    data = read_toml(path, "weights")
    try:
        return cost_config_from_dict(data, base)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
