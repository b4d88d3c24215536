"""Planners by name (ps, mppi, cem): their configs from data (TOML tables, flags) and their builders."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from pydantic.fields import FieldInfo

from dexmpc.planners.cem import CEM, CEMConfig
from dexmpc.planners.mppi import MPPI, MPPIConfig
from dexmpc.planners.predictive_sampling import PredictiveSampling, PSConfig
from dexmpc.planners.rollout_backend import RolloutBackend
from dexmpc.planners.sampling import SamplingConfig, SamplingPlanner

DEFAULT_PLANNER = "ps"
PLANNERS: dict[str, type[SamplingPlanner]] = {"ps": PredictiveSampling, "mppi": MPPI, "cem": CEM}
CONFIGS: dict[str, type[SamplingConfig]] = {name: cls.config_type for name, cls in PLANNERS.items()}
SHARED_PARAMETERS = tuple(f for f in SamplingConfig.model_fields if f != "name")

__all__ = ["CEMConfig", "MPPIConfig", "PSConfig", "PlannerError", "build_planner", "planner_config"]


class PlannerError(ValueError):
    """An unknown planner or a parameter it does not have; the message is one line."""


def planner_names() -> tuple[str, ...]:
    return tuple(PLANNERS)


def config_type(name: object) -> type[SamplingConfig]:
    if name not in CONFIGS:
        raise PlannerError(f"unknown planner {name!r}; choose from {', '.join(PLANNERS)}")
    return CONFIGS[name]  # type: ignore[index]


def owners(parameter: str) -> list[str]:
    """The planners that have `parameter`."""
    return [name for name, cfg in CONFIGS.items() if parameter in cfg.model_fields]


def parameter_field(parameter: str) -> FieldInfo:
    """The pydantic field of `parameter` (its limits and description), from a planner that has it."""
    (owner, *_) = owners(parameter) or [None]
    if owner is None:
        raise PlannerError(f"{parameter} is not a planner parameter")
    return CONFIGS[owner].model_fields[parameter]


def field_limits(field: FieldInfo) -> dict[str, float]:
    """A pydantic field's numeric limits from its Field(ge=, gt=, le=, lt=), e.g. {"ge": 0, "lt": 1}."""
    limits: dict[str, float] = {}
    for constraint in field.metadata:
        for key in ("ge", "gt", "le", "lt"):
            value = getattr(constraint, key, None)
            if value is not None:
                limits[key] = value
    return limits


def planner_config(settings: Mapping, base: SamplingConfig | None = None) -> SamplingConfig:
    """The config `settings` (a [planner] table: `name` and parameters) make over `base`: the same
    planner keeps all of base's values, another planner only the shared sampling ones (K, T, S, O,
    sigma, iterations, shared noise); no base and no name: Predictive Sampling. PlannerError for an
    unknown planner or a parameter of another planner; pydantic's ValidationError for bad values."""
    settings = dict(settings)
    name = settings.pop("name", base.name if base is not None else DEFAULT_PLANNER)
    cls = config_type(name)
    for key in settings:
        if key not in cls.model_fields:
            theirs = owners(key)
            whose = f"a parameter of {' and '.join(theirs)}, not of {name}" if theirs else "not a planner parameter"
            raise PlannerError(f"{key} is {whose} (planner {name}: {', '.join(parameters(name))})")
    kept: dict = {}
    if base is not None:
        kept = base.model_dump() if base.name == name else {f: getattr(base, f) for f in SHARED_PARAMETERS}
        kept.pop("name", None)
    return cls.model_validate({**kept, **settings})


def parameters(name: str) -> list[str]:
    """The parameters of planner `name`, without its name."""
    return [f for f in config_type(name).model_fields if f != "name"]


def numeric_parameters() -> dict[str, bool]:
    """{parameter: whether it is an integer} of every planner's numeric parameters (an int or a
    float, optional or not; not a bool, a tuple or a name)."""
    out: dict[str, bool] = {}
    for cls in CONFIGS.values():
        for key, field in cls.model_fields.items():
            if field.annotation is int or field.annotation in (float, float | None):
                out[key] = field.annotation is int
    return out


def build_planner(
    config: SamplingConfig, backend: RolloutBackend, ctrl_low: np.ndarray, ctrl_high: np.ndarray, seed: int = 0
) -> SamplingPlanner:
    """The planner `config` names, on `backend`, for controls within [ctrl_low, ctrl_high]."""
    return PLANNERS[config.name](config, backend, ctrl_low, ctrl_high, seed=seed)
