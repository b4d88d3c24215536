"""Search spaces: which cost weights a search varies, over which values (grid) or bounds (optimisers).

A space is a small TOML file; every weight it does not name keeps the task's default::

    task = "rolling"                 # optional: the task the space is for (checked)
    description = "free text"        # optional

    [weights.orientation]            # one table per varied weight ("axis")
    values = [1, 2, 5, 10, 20]       # grid values (the grid strategy: every combination)
    low = 1                          # bounds for the optimisers (cmaes, tpe, random)
    high = 2000
    scale = "log"                    # "log" or "linear" (default: linear); log needs low > 0

    [weights.in_hand]                # a vector weight by its name: all three components together
    values = [100, 1000]

    [weights.linear_velocity_z]      # one or more components: NAME_x, NAME_y, NAME_z, NAME_xy, ...
    low = -200
    high = 0

    [planner.temperature]            # a planner parameter, the same keys (MPPI's lambda here)
    low = 0.1
    high = 100
    scale = "log"

An axis needs ``values`` for the grid and ``low``/``high`` for the optimisers; without bounds an
optimiser searches between the smallest and largest value. Values must be valid for the weight
(in_hand, orientation, ... are >= 0; linear_velocity may be negative). Two axes may not set the same
component. The grid size is the product of the axes' value counts.

A ``[planner.NAME]`` axis varies a numeric parameter of the search's planner (sigma, which every
planner has, MPPI's temperature, CEM's num_elites ...; docs/planners.md); its Optuna name, and its
column in the reports, is ``planner.NAME``. Integer parameters take integer values and bounds. Its
values are checked against the planner's own config by `check_planner`, once the planner is known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from pydantic import ValidationError

from dexmpc.cost.weights import (
    TERM_NAMES,
    ConfigError,
    CostConfig,
    Weights,
    cost_config_from_dict,
    read_toml,
    validation_message,
)
from dexmpc.planners.registry import PlannerError, numeric_parameters, planner_config
from dexmpc.planners.sampling import SamplingConfig

VECTOR_TERMS = tuple(n for n, f in Weights.model_fields.items() if isinstance(f.default, tuple))
COMPONENTS = "xyz"
AXIS_KEYS = ("values", "low", "high", "scale")
TOP_KEYS = ("task", "description", "weights", "planner")
SCALES = ("linear", "log")
PLANNER_PREFIX = "planner."  # a planner axis's name: planner.PARAMETER


def parse_axis_name(name: str) -> tuple[str, tuple[int, ...] | None]:
    """``"in_hand_xy"`` -> ("in_hand", (0, 1)); ``"orientation"`` -> ("orientation", None)."""
    if name in TERM_NAMES:
        return name, (tuple(range(3)) if name in VECTOR_TERMS else None)
    for term in VECTOR_TERMS:
        suffix = name.removeprefix(term + "_")
        if suffix != name and suffix and all(c in COMPONENTS for c in suffix):
            if len(set(suffix)) == len(suffix) and list(suffix) == sorted(suffix):
                return term, tuple(COMPONENTS.index(c) for c in suffix)
    vectors = ", ".join(f"{t}_x/_y/_z/_xy..." for t in VECTOR_TERMS)
    raise ConfigError(f"unknown weight {name!r}; valid: {', '.join(TERM_NAMES)} (and components {vectors})")


@dataclass(frozen=True)
class Axis:
    name: str  # as in the file (a planner axis: planner.PARAMETER), and the Optuna parameter name
    term: str  # the weight, or the planner parameter, it sets
    components: tuple[int, ...] | None  # vector components it sets; None for a scalar weight
    values: tuple[float, ...] | None
    low: float | None
    high: float | None
    log: bool
    planner: bool = False  # a planner parameter, not a weight
    integer: bool = False  # integer values only (planner parameters such as num_elites)

    def bounds(self) -> tuple[float, float]:
        """(low, high) for an optimiser; ConfigError if the axis has none."""
        if self.low is not None and self.high is not None:
            return self.low, self.high
        if self.values and len(self.values) >= 2:
            return min(self.values), max(self.values)
        what = "planner parameter" if self.planner else "weight"
        raise ConfigError(f"{what} {self.name!r} has no range for an optimiser: give low and high")

    @property
    def given_values(self) -> tuple[float, ...]:
        """Every number the file gives the axis: its values and its bounds (each must be valid)."""
        bounds = (self.low, self.high) if self.low is not None else ()
        return (*(self.values or ()), *bounds)

    def to_dict(self) -> dict:
        out: dict = {"scale": "log" if self.log else "linear"}
        if self.values is not None:
            out["values"] = list(self.values)
        if self.low is not None:
            out["low"], out["high"] = self.low, self.high
        return out


@dataclass(frozen=True)
class SearchSpace:
    axes: tuple[Axis, ...]
    task: str | None = None
    description: str = ""
    source: str = ""

    @property
    def names(self) -> list[str]:
        return [a.name for a in self.axes]

    def axis(self, name: str) -> Axis:
        return next(a for a in self.axes if a.name == name)

    def grid(self) -> dict[str, list[float]]:
        """{axis: values} for the grid; ConfigError if an axis has no values."""
        missing = [a.name for a in self.axes if not a.values]
        if missing:
            raise ConfigError(f"{self.source}: no grid values for {', '.join(missing)} (give values = [...])")
        return {a.name: list(a.values or ()) for a in self.axes}

    @property
    def grid_size(self) -> int:
        return math.prod(len(a.values) for a in self.axes) if all(a.values for a in self.axes) else 0

    def apply(self, params: dict[str, float], base: CostConfig) -> CostConfig:
        """`base` with the axes set to `params` ({axis name: value}); ConfigError if invalid."""
        weights = base.weights.model_dump()
        for axis in self.axes:
            if axis.planner or axis.name not in params:
                continue
            value = float(params[axis.name])
            if axis.components is None:
                weights[axis.term] = value
            else:
                vector = list(weights[axis.term])
                for i in axis.components:
                    vector[i] = value
                weights[axis.term] = tuple(vector)
        return cost_config_from_dict({"weights": weights}, base)

    @property
    def planner_axes(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if a.planner)

    def planner_values(self, params: dict[str, float]) -> dict[str, float | int]:
        """The planner parameters `params` ({axis name: value}) set: {parameter: value}."""
        return {
            a.term: int(params[a.name]) if a.integer else float(params[a.name])
            for a in self.planner_axes
            if a.name in params
        }

    def check_planner(self, base: SamplingConfig) -> None:
        """ConfigError (one line) unless every value and bound of every planner axis is valid for
        the planner `base` (a parameter of another planner, a value out of its limits)."""
        for axis in self.planner_axes:
            where = f"{self.source}: {axis.name}"
            for value in axis.given_values:
                try:
                    planner_config(self.planner_values({axis.name: value}), base)
                except ValidationError as exc:
                    raise ConfigError(f"{where}: value {value:g} is not valid ({validation_message(exc)})") from None
                except PlannerError as exc:
                    raise ConfigError(f"{where}: {exc}") from None

    def to_dict(self) -> dict:
        """A plain, order-preserving description (stored with a study to detect a changed space)."""
        return {a.name: a.to_dict() for a in self.axes}


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: must be a number (got {value!r})")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be a finite number (got {value!r})")
    return float(value)


def _parse_axis(name: str, table: object, base: CostConfig) -> Axis:
    term, components = parse_axis_name(name)
    axis = _parse_range(f"weights.{name}", table)
    axis = Axis(name, term, components, axis.values, axis.low, axis.high, axis.log)
    probe = SearchSpace((axis,), source=f"weights.{name}")
    for value in axis.given_values:
        try:
            probe.apply({name: value}, base)
        except ConfigError as exc:
            raise ConfigError(f"weights.{name}: value {value:g} is not a valid weight ({exc})") from None
    return axis


def _parse_planner_axis(name: str, table: object) -> Axis:
    numeric = numeric_parameters()
    if name not in numeric:
        raise ConfigError(
            f"planner.{name}: not a numeric planner parameter; valid: {', '.join(numeric)} (docs/planners.md)"
        )
    axis = _parse_range(f"planner.{name}", table, integer=numeric[name])
    return Axis(PLANNER_PREFIX + name, name, None, axis.values, axis.low, axis.high, axis.log, True, numeric[name])


def _parse_range(where: str, table: object, *, integer: bool = False) -> Axis:
    """An axis table's values, bounds and scale (the keys of the module doc), checked as numbers."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table with values and/or low, high (e.g. values = [1, 10])")
    unknown = sorted(set(table) - set(AXIS_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (valid: {', '.join(AXIS_KEYS)})")
    scale = table.get("scale", "linear")
    if scale not in SCALES:
        raise ConfigError(f"{where}.scale: must be one of {', '.join(SCALES)} (got {scale!r})")
    log = scale == "log"

    values: tuple[float, ...] | None = None
    if "values" in table:
        raw = table["values"]
        if not isinstance(raw, list):
            raise ConfigError(f"{where}.values: must be a list of numbers (got {raw!r})")
        if not raw:
            raise ConfigError(f"{where}.values: empty grid (give at least one value)")
        values = tuple(_number(v, f"{where}.values[{i}]") for i, v in enumerate(raw))
        if len(set(values)) != len(values):
            raise ConfigError(f"{where}.values: repeated values {sorted(values)}")

    low = high = None
    if ("low" in table) != ("high" in table):
        raise ConfigError(f"{where}: give both low and high, or neither")
    if "low" in table:
        low, high = _number(table["low"], f"{where}.low"), _number(table["high"], f"{where}.high")
        if not low < high:
            raise ConfigError(f"{where}: low must be < high (got {low:g} >= {high:g})")
    if values is None and low is None:
        raise ConfigError(f"{where}: give values = [...] (grid) and/or low, high (optimisers)")
    if log:
        lowest = low if low is not None else min(values or (1.0,))
        if lowest <= 0:
            raise ConfigError(f"{where}: a log-scale axis needs bounds > 0 (got {lowest:g}); use scale = 'linear'")

    if integer:
        for value in (*(values or ()), *((low, high) if low is not None else ())):
            if value != int(value):
                raise ConfigError(f"{where}: an integer parameter takes whole numbers (got {value:g})")
    return Axis(where, where, None, values, low, high, log)


def parse_space(
    data: dict, base: CostConfig | None = None, *, source: str = "space", task: str | None = None
) -> SearchSpace:
    """Validate a parsed space mapping; `base` (the task's default cost) checks each value."""
    base = base or CostConfig()
    try:
        unknown = sorted(set(data) - set(TOP_KEYS))
        if unknown:
            raise ConfigError(f"unknown top-level key(s) {', '.join(unknown)} (valid: {', '.join(TOP_KEYS)})")
        space_task = data.get("task")
        if space_task is not None and not isinstance(space_task, str):
            raise ConfigError(f"task: must be a task name (got {space_task!r})")
        if task is not None and space_task is not None and space_task != task:
            raise ConfigError(f"the space is for task {space_task!r}, not {task!r}")
        description = data.get("description", "")
        if not isinstance(description, str):
            raise ConfigError("description: must be a string")
        weights = data.get("weights", {})
        planner = data.get("planner", {})
        for key, table in (("weights", weights), ("planner", planner)):
            if not isinstance(table, dict):
                raise ConfigError(f"{key}: must be tables of axes, e.g. [{key}.NAME]")
        if not weights and not planner:
            raise ConfigError(
                "nothing to vary: add a [weights.NAME] or [planner.NAME] table, e.g. [weights.orientation]"
            )
        axes = tuple(_parse_axis(str(name), table, base) for name, table in weights.items())
        axes += tuple(_parse_planner_axis(str(name), table) for name, table in planner.items())
        claimed: dict[tuple[str, int | None], str] = {}
        for axis in axes:
            for comp in axis.components if axis.components is not None else (None,):
                key = (axis.term, comp)
                if key in claimed:
                    raise ConfigError(f"weights {claimed[key]!r} and {axis.name!r} both set {axis.term} {comp}")
                claimed[key] = axis.name
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return SearchSpace(axes, task=space_task, description=description, source=source)


def load_space(path: str | Path, base: CostConfig | None = None, *, task: str | None = None) -> SearchSpace:
    """Read and validate a space file (see the module doc); ConfigError with a one-line message."""
    data = read_toml(path, "search space")
    return parse_space(data, base, source=str(path), task=task)


def default_space_path(task: str) -> Path:
    """The shipped default space of `task` (dexmpc/tuning/spaces/TASK.toml)."""
    path = Path(str(resources.files("dexmpc.tuning") / "spaces" / f"{task}.toml"))
    if not path.is_file():
        shipped = sorted(p.stem for p in path.parent.glob("*.toml"))
        raise ConfigError(
            f"no default search space for task {task!r} (shipped: {', '.join(shipped)}); give --space FILE"
        )
    return path
