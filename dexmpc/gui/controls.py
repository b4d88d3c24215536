"""The GUI's controls as data, generated from the configs: one per cost weight (component), with
bounds from the task's shipped search space where it names the weight, and one per numeric
parameter of the running planner's config, with the config's own bounds.

A weight the space does not name gets a range around its value: log over two decades each way
when it is > 0, linear [0, UNNAMED_HIGH] when it is 0, and linear +-UNNAMED_HIGH for the signed
linear-velocity weights (negative rewards velocity).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import get_args

from pydantic.fields import FieldInfo

from dexmpc.cost.weights import TERM_NAMES, ConfigError, CostConfig, cost_config_from_dict
from dexmpc.planners.registry import field_limits, numeric_parameters
from dexmpc.planners.sampling import SamplingConfig
from dexmpc.tasks.registry import get_task_class
from dexmpc.tuning.space import COMPONENTS, VECTOR_TERMS, Axis, SearchSpace, default_space_path, load_space

UNNAMED_DECADES = 2.0  # a positive weight no space names: its value x/÷ 10^2
SLIDER_STEPS = 1000  # slider resolution over its range
UNNAMED_HIGH = 100.0  # a zero weight no space names: [0, 100]; a signed one: [-100, 100]
SIGNED_TERMS = ("linear_velocity",)  # weights that may be negative (dexmpc.cost.weights)
# planner fields without a control: lock-step only (the GUI runs in real time), or meaningful only
# with randomized rollouts, which need their parameter ranges, or with a plan library, which needs
# its file (a weights file's [planner] table)
NO_PLANNER_CONTROL = ("iterations", "variants", "risk_alpha", "risk_aversion", "library_candidates")
LOG_RATIO = 100.0  # a range whose high / low is at least this gets a log slider
OPEN_LOW_LOG = 1e-3  # the low end of a log slider for a parameter bounded only by > 0


@dataclass(frozen=True)
class Control:
    """One numeric control: a weight (term, component) or a planner parameter (term None)."""

    name: str
    low: float
    high: float
    log: bool
    term: str | None = None
    component: int | None = None
    integer: bool = False
    optional: bool = False  # the parameter may be None (mppi's temperature: adapted)

    def check(self, value: float) -> float:
        """`value` if within the bounds (a whole number for an integer); ConfigError (one line) otherwise."""
        if not isinstance(value, int | float) or not math.isfinite(value) or not self.low <= value <= self.high:
            raise ConfigError(f"{self.name}: {value!r} is out of bounds [{self.low:g}, {self.high:g}]")
        if self.integer and value != round(value):
            raise ConfigError(f"{self.name}: {value!r} is not a whole number")
        return round(value) if self.integer else float(value)

    def to_slider(self, value: float) -> float:
        """The slider's position for `value` (log10 of it on a log scale)."""
        return math.log10(value) if self.log else value

    def from_slider(self, position: float) -> float:
        value = 10.0**position if self.log else position
        value = min(max(value, self.low), self.high)  # the slider's rounding may step just outside
        return round(value) if self.integer else value

    @property
    def slider_range(self) -> tuple[float, float]:
        return (self.to_slider(self.low), self.to_slider(self.high))


def weight_value(cost: CostConfig, control: Control) -> float:
    value = getattr(cost.weights, control.term)
    return float(value if control.component is None else value[control.component])


def with_weight(cost: CostConfig, control: Control, value: float) -> CostConfig:
    """`cost` with the control's weight (component) set to `value` (checked against its bounds)."""
    value = control.check(value)
    current = getattr(cost.weights, control.term)
    if control.component is None:
        new: float | list[float] = value
    else:
        new = list(current)
        new[control.component] = value
    return cost_config_from_dict({"weights": {control.term: new}}, cost)


def task_space(task: str, cost: CostConfig) -> SearchSpace | None:
    """The task's shipped search space, or None where it has none."""
    try:
        return load_space(default_space_path(task), cost, task=task)
    except ConfigError:
        return None


def _axis_for(space: SearchSpace | None, term: str, component: int | None) -> Axis | None:
    for axis in space.axes if space is not None else ():
        if axis.term == term and (component is None or axis.components is None or component in axis.components):
            return axis
    return None


def _bounds(term: str, value: float, axis: Axis | None) -> tuple[float, float, bool]:
    if axis is not None:
        low, high = axis.bounds()
        low, high = min(low, value), max(high, value)  # the current value is always reachable
        log = axis.log and low > 0
        return low, high, log
    if term in SIGNED_TERMS:
        reach = max(UNNAMED_HIGH, 2.0 * abs(value))
        return -reach, reach, False
    if value > 0:
        return value / 10**UNNAMED_DECADES, value * 10**UNNAMED_DECADES, True
    return 0.0, UNNAMED_HIGH, False


def weight_controls(task: str, cost: CostConfig) -> list[Control]:
    """A control per weight (per component of a vector weight), in the order of Table II: the
    terms the task offers for tuning, and any other its cost weighs (Panda Actuator without an
    arm, or Landing on rolling, would be sliders that do nothing)."""
    space = task_space(task, cost)
    shown = set(get_task_class(task).tunable_terms) | set(cost.weights.weighed_terms())
    controls = []
    for term in (t for t in TERM_NAMES if t in shown):
        components: tuple[int | None, ...] = tuple(range(3)) if term in VECTOR_TERMS else (None,)
        for component in components:
            name = term if component is None else f"{term}_{COMPONENTS[component]}"
            value = getattr(cost.weights, term)
            value = float(value if component is None else value[component])
            low, high, log = _bounds(term, value, _axis_for(space, term, component))
            controls.append(Control(name, low, high, log, term=term, component=component))
    return controls


def _limits(field: FieldInfo) -> tuple[float, float]:
    """A field's closed range for a slider: its ge/le, or just inside its gt/lt."""
    bounds = field_limits(field)
    low, high = bounds.get("ge", bounds.get("gt")), bounds.get("le", bounds.get("lt"))
    if "lt" in bounds:
        high -= (high - low) / SLIDER_STEPS
    if "gt" in bounds:
        low = OPEN_LOW_LOG if high - low > 1.0 / OPEN_LOW_LOG else low + (high - low) / SLIDER_STEPS
    return float(low), float(high)


def planner_controls(config: SamplingConfig) -> list[Control]:
    """A control per numeric parameter of `config`'s planner, with the config's bounds."""
    numeric = numeric_parameters()  # {name: whether it is an integer}
    controls = []
    for name, field in type(config).model_fields.items():
        if name not in numeric or name in NO_PLANNER_CONTROL:
            continue
        low, high = _limits(field)
        log = low > 0 and high / low >= LOG_RATIO
        optional = type(None) in get_args(field.annotation)
        controls.append(Control(name, low, high, log, integer=numeric[name], optional=optional))
    return controls
