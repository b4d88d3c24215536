"""The hand-parameter file `dexmpc calibrate --out` writes and `dexmpc run --hand-params` reads.

    [hand]      # HandParams overrides (dexmpc/models/p0_params.py): numbers, or lists for tuples
    palm_tilt_deg = 18.5
    [physics]   # factors on the scene's physics, named as --perturb names them
    friction = 0.7
    [fit]       # what the calibration measured (read by people, ignored here)

Every key is checked: an unknown one, a wrong type or a list of the wrong length is a one-line
ConfigError naming the file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from dexmpc.cost.weights import ConfigError, read_toml
from dexmpc.models.p0_params import HandParams
from dexmpc.plants.twin import parse_perturbation
from dexmpc.runtime.outputs import toml_value, write_text_atomic

TABLES = ("hand", "physics", "fit")


@dataclass(frozen=True)
class HandCalibration:
    """Our model's parameters for a run: `hand` (the scene's HandParams) and `physics` factors."""

    hand: HandParams = field(default_factory=HandParams)
    physics: dict[str, float] = field(default_factory=dict)

    def hand_changes(self) -> dict[str, Any]:
        """The overridable HandParams values that differ from the drawing's (what its [hand] set;
        `hand_overrides` below reads such a table)."""
        return {
            key: getattr(self.hand, key)
            for key, value in overridable_fields().items()
            if getattr(self.hand, key) != value
        }


def overridable_fields() -> dict[str, Any]:
    """HandParams fields a file may set, with their defaults: numbers and tuples of numbers (not
    the per-finger and thumb records)."""
    defaults = HandParams()
    out = {}
    for f in fields(HandParams):
        value = getattr(defaults, f.name)
        if isinstance(value, float) or (isinstance(value, tuple) and all(isinstance(v, float) for v in value)):
            out[f.name] = value
    return out


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number (got {value!r})")
    return float(value)


def hand_overrides(table: Any, where: str = "hand") -> dict[str, Any]:
    """A [hand] table checked against HandParams: {field: float or tuple}; ConfigError (one line)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a table ([hand])")
    allowed = overridable_fields()
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key not in allowed:
            raise ConfigError(f"unknown hand parameter {key!r}; choose from {', '.join(allowed)}")
        default = allowed[key]
        if isinstance(default, tuple):
            if not isinstance(value, list) or len(value) != len(default):
                raise ConfigError(f"hand parameter {key} must be a list of {len(default)} numbers (got {value!r})")
            out[key] = tuple(_number(v, f"hand parameter {key}") for v in value)
        else:
            out[key] = _number(value, f"hand parameter {key}")
    return out


def load_hand_params(path: str | Path) -> HandCalibration:
    """The file at `path` (see the module's doc); ConfigError (one line, naming the file)."""
    data = read_toml(path, "hand parameters")
    try:
        unknown = [key for key in data if key not in TABLES]
        if unknown:
            raise ConfigError(f"unknown table {unknown[0]!r}; a hand-parameter file has {', '.join(TABLES)}")
        hand = replace(HandParams(), **hand_overrides(data.get("hand", {})))
        physics_table = data.get("physics", {})
        if not isinstance(physics_table, dict):
            raise ConfigError("physics must be a table ([physics])")
        physics = parse_perturbation(physics_table) if physics_table else {}
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return HandCalibration(hand, physics)


def hand_params_toml(hand: dict[str, Any], physics: dict[str, float], fit: dict[str, Any] | None = None) -> str:
    """The file's text for `hand` overrides, `physics` factors and an informative `fit` table."""
    lines = ["# dexmpc hand parameters (dexmpc run --hand-params FILE); see docs/calibration.md", "", "[hand]"]
    lines += [f"{key} = {toml_value(value)}" for key, value in hand.items()]
    lines += ["", "[physics]"] + [f"{key} = {toml_value(value)}" for key, value in physics.items()]
    if fit:
        lines += ["", "[fit]"] + [f"{key} = {toml_value(value)}" for key, value in fit.items()]
    return "\n".join(lines) + "\n"


def write_hand_params(
    path: str | Path, hand: dict[str, Any], physics: dict[str, float], fit: dict | None = None
) -> Path:
    """The file at `path`, atomically (ConfigError, one line, if it cannot be written)."""
    return write_text_atomic(path, hand_params_toml(hand, physics, fit))
