"""argparse value types shared by the subcommands: one-line messages, no tracebacks."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from pydantic.fields import FieldInfo

from dexmpc.planners.registry import field_limits
from dexmpc.runtime.over_seeds import parse_seeds
from dexmpc.runtime.spec import MAX_DURATION_S, SEED_LIMIT


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


def number(*, allow_zero: bool = False, what: str = "number", high: float | None = None) -> Callable[[str], float]:
    """A finite float > 0 (or >= 0 with allow_zero), at most `high`; `what` names it in the error message."""

    def parse(text: str) -> float:
        value = _float(text)
        if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
            bound = ">= 0" if allow_zero else "> 0"
            raise argparse.ArgumentTypeError(f"must be a finite {what} {bound} (got {text!r})")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be a {what} of at most {high:g} (got {text!r})")
        return value

    return parse


def integer(low: int, high: int | None = None) -> Callable[[str], int]:
    """An int in [low, high] (no upper bound when high is None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low or (high is not None and value > high):
            bounds = f">= {low}" if high is None else f"between {low} and {high}"
            raise argparse.ArgumentTypeError(f"must be {bounds} (got {value})")
        return value

    return parse


def interval(
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    what: str = "number",
) -> Callable[[str], float]:
    """A finite float within the given limits (pydantic's names: ge, gt, le, lt)."""
    low, high = ge if gt is None else gt, le if lt is None else lt
    shown = (
        f"{'[' if gt is None else '('}{'-inf' if low is None else f'{low:g}'}, "
        f"{'inf' if high is None else f'{high:g}'}{']' if lt is None else ')'}"
    )

    def parse(text: str) -> float:
        value = _float(text)
        inside = (
            math.isfinite(value)
            and (ge is None or value >= ge)
            and (gt is None or value > gt)
            and (le is None or value <= le)
            and (lt is None or value < lt)
        )
        if not inside:
            raise argparse.ArgumentTypeError(f"must be a finite {what} in {shown} (got {text!r})")
        return value

    return parse


def fraction(*, what: str = "fraction") -> Callable[[str], float]:
    """A float in [0, 1)."""
    return interval(ge=0.0, lt=1.0, what=what)


def from_field(field: FieldInfo, *, what: str = "number") -> Callable[[str], float] | Callable[[str], int]:
    """The argparse type of a pydantic float field, or of an int field with a lower limit: the field's
    limits, so the flag and the model agree."""
    limits = field_limits(field)
    if field.annotation is int:
        low = limits["ge"] if "ge" in limits else limits["gt"] + 1
        high = limits["le"] if "le" in limits else limits["lt"] - 1 if "lt" in limits else None
        return integer(int(low), None if high is None else int(high))
    return interval(**limits, what=what)


def on_off(text: str) -> bool:
    """A switch: on or off."""
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"must be on or off (got {text!r})")
    return text == "on"


def point3(text: str) -> tuple[float, float, float]:
    """X,Y,Z: three finite floats separated by commas."""
    parts = text.split(",")
    values = [_float(part.strip()) for part in parts]
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"must be three finite numbers X,Y,Z (got {text!r})")
    return (values[0], values[1], values[2])


def point3_or_settled(text: str) -> tuple[float, float, float] | str:
    """X,Y,Z (see point3) or the word `settled`."""
    return "settled" if text.strip() == "settled" else point3(text)


def named_angles(text: str) -> dict[str, float]:
    """NAME=RAD,...: actuator angles by name (the names are checked by the task)."""
    out: dict[str, float] = {}
    for part in (p.strip() for p in text.split(",")):
        name, sep, value = part.partition("=")
        angle = _float(value.strip()) if sep else math.nan
        if not name.strip() or not math.isfinite(angle):
            raise argparse.ArgumentTypeError(
                f"must be NAME=RAD pairs separated by commas, e.g. thumb_cmc=0.6 (got {text!r})"
            )
        out[name.strip()] = angle
    return out


def seed(text: str) -> int:
    """A random seed: an integer in [0, 2**32)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= value < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"a seed must be an integer from 0 to {SEED_LIMIT - 1} (got {value})")
    return value


def seed_list(text: str) -> list[int]:
    """--seeds: N, A-B or a list; each seed checked as every command checks one (`seed`)."""
    try:
        return [seed(str(value)) for value in parse_seeds(text)]
    except ValueError as exc:
        try:
            int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return [seed(text)]  # one integer out of range (e.g. -1): the message every command gives


positive_seconds = number(what="number of seconds")
non_negative_seconds = number(allow_zero=True, what="number of seconds")
duration_seconds = number(what="number of seconds", high=MAX_DURATION_S)  # simulated; 24 h at most


def lookahead(text: str) -> float | str:
    """--lookahead: 'auto' or seconds in [0, MAX_LOOKAHEAD_S]."""
    from dexmpc.planners.sampling import MAX_LOOKAHEAD_S

    if text == "auto":
        return text
    return interval(ge=0.0, le=MAX_LOOKAHEAD_S, what="lookahead in seconds")(text)
