"""The reply a proposer must give, as one spec: the weights template, the JSON schema, the validator.

`TERM_SPECS` (meaning, units, generic bounds of each of the eight weights of
`dexmpc.cost.weights.Weights`) and a task's `term_ranges` (its allowed range per weight, derived
from the task's shipped defaults and search space) drive three things that must agree:

- the Python-like weights template in the prompt (`weights_template`),
- the JSON schema sent to the provider's structured-output mode (`reply_json_schema`),
- the pydantic model that re-validates every reply locally (`reply_model`, `parse_reply`).

A reply is accepted only if it is exactly one JSON object (nothing around it), with exactly the
schema's keys, finite numbers within bounds, and no instruction-like text in its free-text fields.
`parse_reply` returns the reasons for a rejection, one short line each, to log and send back to the
model for repair.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from functools import cache
from itertools import product
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from dexmpc.cost.objective import DEFAULT_NORMS
from dexmpc.cost.weights import TERM_NAMES, ConfigError, CostConfig, Weights, cost_config_from_dict
from dexmpc.tasks.base import Task
from dexmpc.tasks.registry import get_task_class
from dexmpc.tuning.space import default_space_path, load_space

MAX_TEXT = 2000  # characters per free-text field
MAX_CRITERIA = 8


@dataclass(frozen=True)
class TermSpec:
    """One weight of Table II: how many components, its generic range, what it does.

    low/high is the range every task allows at least; `term_ranges` widens it per task so that the
    task's shipped weights fit.
    """

    name: str
    size: int  # 1: a scalar; 3: one weight per hand-frame axis (x, y, z)
    low: float
    high: float
    meaning: str
    residual: str  # the residual the weight multiplies, with units
    baseline: float | tuple[float, float, float]  # neutral starting value in the template


TERM_SPECS: dict[str, TermSpec] = {
    spec.name: spec
    for spec in (
        TermSpec(
            "in_hand",
            3,
            0.0,
            5000.0,
            "keeps the ball at its resting point in the palm; one weight per hand-frame axis",
            "ball position minus its resting point, per axis (m)",
            (100.0, 100.0, 100.0),
        ),
        TermSpec(
            "orientation",
            1,
            0.0,
            5000.0,
            "turns the ball towards the task's target orientation (rolling: 60 deg ahead about the axis)",
            "rotation vector from the target to the ball orientation (rad)",
            10.0,
        ),
        TermSpec(
            "linear_velocity",
            3,
            -2000.0,
            2000.0,
            "ball linear velocity per hand-frame axis: a positive weight damps motion along that axis, "
            "a negative weight rewards motion along +axis (e.g. negative z pushes the ball up)",
            "ball linear velocity, per axis (m/s)",
            (0.0, 0.0, 0.0),
        ),
        TermSpec(
            "height",
            1,
            0.0,
            5000.0,
            "drives the ball to the task's desired height above the palm (flipping)",
            "ball height above its resting point minus the desired height (m)",
            0.0,
        ),
        TermSpec(
            "flat_hand",
            1,
            0.0,
            5000.0,
            "pulls the finger joints towards a flat, open hand",
            "hand joint angles minus the flat pose (rad, 11 joints)",
            0.0,
        ),
        TermSpec(
            "hold_ball",
            1,
            0.0,
            5000.0,
            "pulls the finger joints towards a relaxed cupped pose that cradles the ball",
            "hand joint angles minus the holding pose (rad, 11 joints)",
            10.0,
        ),
        TermSpec(
            "faive_actuator",
            1,
            0.0,
            100.0,
            "penalises fast finger motion (smoother, slower hand)",
            "hand joint velocities (rad/s, 11 joints)",
            0.1,
        ),
        TermSpec(
            "panda_actuator",
            1,
            0.0,
            1000.0,
            "penalises fast arm motion (only when the hand is mounted on the Panda arm)",
            "arm joint velocities (rad/s)",
            0.0,
        ),
        TermSpec(
            "landing",
            1,
            0.0,
            50000.0,
            "keeps a ball in flight coming down over the palm: penalises where it would land (flipping)",
            "where the ball would come back down to the palm's height, minus its In Hand point (m, x and y)",
            0.0,
        ),
    )
}
assert tuple(TERM_SPECS) == TERM_NAMES


@dataclass(frozen=True)
class TermRange:
    """The values a proposer may give one weight (every component of a vector weight).

    log: the weight is non-negative and spans decades, so it is moved by factors (x0.5, x2, x10);
    0 switches the term off. Otherwise (a signed weight) it is moved linearly across zero.
    """

    low: float
    high: float
    log: bool

    def clip(self, value: float) -> float:
        return float(min(max(float(value), self.low), self.high))

    def text(self) -> str:
        bounds = f"[{_short(self.low)}, {_short(self.high)}]"
        if self.log:
            return f"{bounds}, log scale: change it by factors (x0.5, x2, x10), 0 turns it off"
        return f"{bounds}, linear, negative allowed"


LOG_MARGIN = 10.0  # a log-scale range reaches a decade above the largest shipped value
LINEAR_MARGIN = 2.0  # a signed range reaches twice the largest shipped magnitude, both signs


def _short(value: float) -> str:
    return f"{value:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def _nice_ceil(value: float) -> float:
    """The smallest 1, 2 or 5 times a power of ten that is >= value (> 0)."""
    decade = 10.0 ** math.floor(math.log10(value))
    return next(m * decade for m in (1.0, 2.0, 5.0, 10.0) if m * decade >= value * (1 - 1e-12))


def generic_ranges() -> dict[str, TermRange]:
    """Every term's generic range (TERM_SPECS), for code that knows no task."""
    return {name: TermRange(spec.low, spec.high, spec.low >= 0) for name, spec in TERM_SPECS.items()}


def _option_choices(task_cls: type) -> dict[str, tuple]:
    """The values of each task option that changes the task's defaults: the class's `option_choices`
    (a class without the declaration: none, one variant)."""
    return {k: tuple(v) for k, v in dict(getattr(task_cls, "option_choices", Task.option_choices)).items()}


def default_variants(task: str) -> list[dict[str, Any]]:
    """One options dict per variant of the task's defaults (rolling: one per axis; others: ``[{}]``)."""
    choices = _option_choices(get_task_class(task))
    return [dict(zip(choices, combo, strict=True)) for combo in product(*choices.values())]


def shipped_values(task: str) -> dict[str, list[float]]:
    """Every value the project ships for each weight of `task`: its defaults over all variants, and its
    search space's grid values and bounds (dexmpc/tuning/spaces/TASK.toml, if there is one)."""
    cls = get_task_class(task)
    values: dict[str, list[float]] = {name: [] for name in TERM_NAMES}
    base = None
    for options in default_variants(task):
        cost, _planner = cls.defaults_for(**options)
        base = base or cost
        for name, value in cost.weights.model_dump().items():
            values[name].extend(float(v) for v in (value if isinstance(value, tuple) else (value,)))
    try:
        space = load_space(default_space_path(task), base, task=task)
    except ConfigError:  # no shipped space for this task
        return values
    for axis in space.axes:
        values[axis.term].extend(axis.values or ())
        if axis.low is not None:
            values[axis.term].extend((axis.low, axis.high))
    return values


@cache
def term_ranges(task: str) -> dict[str, TermRange]:
    """Each weight's allowed range for `task`: the generic range widened to hold every shipped value.

    Non-negative terms (log scale) reach `LOG_MARGIN` times the largest shipped value, rounded up
    to 1, 2 or 5 times a power of ten; the signed linear_velocity reaches `LINEAR_MARGIN` times the
    largest shipped magnitude on both sides of zero.
    """
    out = {}
    shipped = shipped_values(task)
    for name, generic in generic_ranges().items():
        values = shipped[name]
        if generic.log:
            top = max(values, default=0.0)
            high = max(generic.high, _nice_ceil(LOG_MARGIN * top)) if top > 0 else generic.high
            out[name] = TermRange(generic.low, high, True)
        else:
            reach = max((abs(v) for v in values), default=0.0)
            bound = _nice_ceil(LINEAR_MARGIN * reach) if reach > 0 else 0.0
            out[name] = TermRange(min(generic.low, -bound), max(generic.high, bound), False)
    return out


def _ranges_or_generic(ranges: dict[str, TermRange] | None) -> dict[str, TermRange]:
    return ranges if ranges is not None else generic_ranges()

# Free text a proposer writes is fed back into later prompts: reject what reads like instructions
# to the system (prompt injection, commands, code) rather than observations about the hand.
_INSTRUCTION_PATTERNS: tuple[tuple[str, re.Pattern[str]], ...] = tuple(
    (label, re.compile(pattern, re.IGNORECASE | re.MULTILINE))
    for label, pattern in (
        (
            "asks to ignore instructions",
            r"\b(ignore|disregard|forget|override)\b.{0,40}\b(instructions?|prompts?|rules)\b",
        ),
        ("addresses the system prompt", r"\bsystem\s+prompt\b|\byou\s+are\s+now\b|\bnew\s+instructions?\b"),
        ("contains chat-role markup", r"<\|[a-z_]+\|>|^\s*(system|assistant|user)\s*:|</?(system|assistant|user)>"),
        (
            "contains shell or code",
            r"\b(os\.system|subprocess|eval\s*\(|exec\s*\(|__import__|rm\s+-rf|sudo\s|curl\s|wget\s)",
        ),
        ("contains a code block", r"```"),
        ("asks for credentials", r"\b(api[\s_-]?key|password|credential)s?\b"),
        ("contains a URL", r"\bhttps?://"),
    )
)


def task_terms(task_name: str, task_cls: type | None = None) -> tuple[str, ...]:
    """The weights a proposer may set for a task: its class's `tunable_terms` (`task_cls`, else the
    registered task's; a class without the declaration: all but the arm term), in TERM_NAMES order."""
    cls = task_cls if task_cls is not None else get_task_class(task_name)
    declared = getattr(cls, "tunable_terms", Task.tunable_terms)
    unknown = set(declared) - set(TERM_NAMES)
    if unknown:
        raise ConfigError(f"task {task_name!r} declares unknown terms: {', '.join(sorted(unknown))}")
    return tuple(t for t in TERM_NAMES if t in declared)


def _number(bounds: TermRange) -> Any:
    return Annotated[float, Field(ge=bounds.low, le=bounds.high)]


def _field_type(spec: TermSpec, bounds: TermRange) -> Any:
    if spec.size == 1:
        return _number(bounds)
    return Annotated[list[_number(bounds)], Field(min_length=spec.size, max_length=spec.size)]


_STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
_Text = Annotated[str, Field(max_length=MAX_TEXT)]


def reply_model(terms: tuple[str, ...], ranges: dict[str, TermRange] | None = None) -> type[BaseModel]:
    """A pydantic model of the reply for exactly these weight terms (all required, within `ranges`:
    a task's `term_ranges`; None: the generic ranges)."""
    bounds = _ranges_or_generic(ranges)
    weight_fields: dict[str, Any] = {name: (_field_type(TERM_SPECS[name], bounds[name]), ...) for name in terms}
    weights = create_model("ProposedWeights", __config__=_STRICT, **weight_fields)
    return create_model(
        "WeightsReply",
        __config__=_STRICT,
        observation=(_Text, ...),
        previous_run_succeeded=(bool | None, ...),
        reasoning=(_Text, ...),
        success_criteria=(
            Annotated[list[Annotated[str, Field(max_length=300)]], Field(min_length=1, max_length=MAX_CRITERIA)],
            ...,
        ),
        weights=(weights, ...),
    )


def reply_json_schema(
    terms: tuple[str, ...], *, numeric_bounds: bool = True, ranges: dict[str, TermRange] | None = None
) -> dict:
    """The JSON schema of the reply, written out for structured-output modes.

    Hand-written rather than pydantic's (which uses prefixItems for tuples and $defs) so it stays
    within what OpenAI's strict json_schema mode accepts. ``numeric_bounds=False`` moves the bounds
    into descriptions, for modes without numeric constraints (Anthropic's output_config format).
    `ranges` as for `reply_model`.
    """
    all_bounds = _ranges_or_generic(ranges)

    def number(bounds: TermRange) -> dict:
        out: dict[str, Any] = {"type": "number"}
        if numeric_bounds:
            out |= {"minimum": bounds.low, "maximum": bounds.high}
        return out

    props: dict[str, Any] = {}
    for name in terms:
        spec, bounds = TERM_SPECS[name], all_bounds[name]
        desc = f"{spec.meaning}; allowed range {bounds.text()}"
        if spec.size == 1:
            props[name] = {**number(bounds), "description": desc}
        else:
            props[name] = {"type": "array", "items": number(bounds), "description": desc + "; per component (x, y, z)"}
            if numeric_bounds:
                props[name] |= {"minItems": spec.size, "maxItems": spec.size}
    criteria: dict[str, Any] = {"type": "array", "items": {"type": "string"}}
    if numeric_bounds:
        criteria |= {"minItems": 1, "maxItems": MAX_CRITERIA}
    return {
        "type": "object",
        "additionalProperties": False,
        "required": ["observation", "previous_run_succeeded", "reasoning", "success_criteria", "weights"],
        "properties": {
            "observation": {
                "type": "string",
                "description": "what the frames and metrics of the last run show (empty on the first iteration)",
            },
            "previous_run_succeeded": {
                "type": ["boolean", "null"],
                "description": "whether the last run met your success criteria (null on the first iteration)",
            },
            "reasoning": {"type": "string", "description": "why these weights, compared with earlier iterations"},
            "success_criteria": {
                **criteria,
                "description": "how to judge the run with these weights: expected observations and metrics",
            },
            "weights": {
                "type": "object",
                "additionalProperties": False,
                "required": list(terms),
                "properties": props,
            },
        },
    }


@dataclass
class ParsedReply:
    """The outcome of validating one reply: the data if accepted, else the reasons."""

    reply: BaseModel | None
    reasons: list[str]

    @property
    def accepted(self) -> bool:
        return self.reply is not None


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed (numbers must be finite)")


def _loc(loc: tuple) -> str:
    return ".".join(str(x) for x in loc) or "reply"


def _validation_reasons(exc: ValidationError, terms: tuple[str, ...]) -> list[str]:
    reasons = []
    for err in exc.errors():
        where = _loc(err["loc"])
        kind = err["type"]
        if kind == "extra_forbidden":
            allowed = ", ".join(terms) if err["loc"][:1] == ("weights",) else "the schema's keys"
            reasons.append(f"{where}: unknown key (allowed: {allowed})")
        elif kind == "missing":
            reasons.append(f"{where}: missing")
        elif kind == "finite_number":
            reasons.append(f"{where}: must be a finite number")
        else:
            reasons.append(f"{where}: {err['msg']}")
    return reasons


def _strings(obj: Any, path: str = "") -> list[tuple[str, str]]:
    if isinstance(obj, str):
        return [(path or "reply", obj)]
    if isinstance(obj, dict):
        return [item for k, v in obj.items() for item in _strings(v, f"{path}.{k}" if path else str(k))]
    if isinstance(obj, list):
        return [item for i, v in enumerate(obj) for item in _strings(v, f"{path}.{i}")]
    return []


def instruction_reasons(data: Any) -> list[str]:
    """Reasons why free text in `data` reads like instructions to the system, not observations."""
    reasons = []
    for where, text in _strings(data):
        for label, pattern in _INSTRUCTION_PATTERNS:
            if pattern.search(text):
                reasons.append(f"{where}: {label}; write only observations and reasoning about the hand")
                break
    return reasons


def parse_reply(text: str | None, terms: tuple[str, ...], ranges: dict[str, TermRange] | None = None) -> ParsedReply:
    """Validate a reply's text strictly (weights within `ranges`, see `reply_model`); never raises."""
    if text is None or not text.strip():
        return ParsedReply(None, ["empty reply: expected one JSON object"])
    stripped = text.strip()
    if not (stripped.startswith("{") and stripped.endswith("}")):
        start, end = stripped.find("{"), stripped.rfind("}")
        if start >= 0 and end > start:
            return ParsedReply(
                None, ["text around the JSON object: reply with the JSON object only, no prose or fences"]
            )
        return ParsedReply(None, ["not JSON: expected one JSON object"])
    try:
        data = json.loads(stripped, object_pairs_hook=_no_duplicates, parse_constant=_reject_constant)
    except _DuplicateKey as exc:
        return ParsedReply(None, [f"duplicate key {exc.args[0]!r}"])
    except json.JSONDecodeError as exc:
        return ParsedReply(None, [f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"])
    except ValueError as exc:  # NaN / Infinity
        return ParsedReply(None, [str(exc)])
    if not isinstance(data, dict):
        return ParsedReply(None, ["not a JSON object"])
    reasons: list[str] = []
    model = reply_model(terms, ranges)
    reply = None
    try:
        reply = model.model_validate(data)
    except ValidationError as exc:
        reasons.extend(_validation_reasons(exc, terms))
    reasons.extend(instruction_reasons({k: v for k, v in data.items() if k != "weights"}))
    if reasons:
        return ParsedReply(None, reasons)
    return ParsedReply(reply, [])


def weights_dict(weights: Weights, terms: tuple[str, ...]) -> dict[str, Any]:
    """The `terms` of `weights` as plain JSON values (lists for vectors)."""
    dumped = weights.model_dump()
    return {name: list(dumped[name]) if isinstance(dumped[name], tuple) else dumped[name] for name in terms}


def merged_cost(proposed: dict[str, Any], base: CostConfig) -> CostConfig:
    """The task's default cost with the proposed weights over it (terms not proposed keep the base)."""
    return cost_config_from_dict({"weights": dict(proposed)}, base)


def baseline_weights(terms: tuple[str, ...]) -> dict[str, Any]:
    """The template's neutral starting values (not a tuned solution)."""
    out: dict[str, Any] = {}
    for name in terms:
        value = TERM_SPECS[name].baseline
        out[name] = list(value) if isinstance(value, tuple) else value
    return out


def clip_weights(
    weights: dict[str, Any], terms: tuple[str, ...], ranges: dict[str, TermRange] | None = None
) -> dict[str, Any]:
    """Clamp every component into its term's range (for proposers that compute weights)."""
    bounds = _ranges_or_generic(ranges)
    out: dict[str, Any] = {}
    for name in terms:
        value = weights[name]
        if TERM_SPECS[name].size == 1:
            out[name] = bounds[name].clip(value)
        else:
            out[name] = [bounds[name].clip(v) for v in value]
    return out


def _fmt_value(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "[" + ", ".join(f"{float(v):g}" for v in value) + "]"
    return f"{float(value):g}"


def weights_template(
    terms: tuple[str, ...],
    base: CostConfig,
    values: dict[str, Any] | None = None,
    ranges: dict[str, TermRange] | None = None,
) -> str:
    """Python-like lines ``"name": value,  # meaning; residual; norm; range`` for the prompt."""
    values = values or baseline_weights(terms)
    all_bounds = _ranges_or_generic(ranges)
    lines = []
    for name in terms:
        spec = TERM_SPECS[name]
        norm = base.norms.get(name, DEFAULT_NORMS[name])
        norm_text = norm.name + (f"(p={norm.param:g})" if norm.param else "")
        bounds = ("each in " if spec.size > 1 else "in ") + all_bounds[name].text()
        lines.append(
            f'    "{name}": {_fmt_value(values[name])},  # {spec.meaning}. '
            f"Residual: {spec.residual}; norm: {norm_text}; {bounds}"
        )
    return "\n".join(lines)


def format_weights(weights: dict[str, Any]) -> str:
    """One-line ``name=value`` rendering for tables and logs."""
    return ", ".join(f"{k}={_fmt_value(v)}" for k, v in weights.items())
