"""argparse value types shared by the subcommands: one-line messages, no tracebacks."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from dexmpc.runtime.spec import MAX_DURATION_S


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


def fraction(*, what: str = "fraction") -> Callable[[str], float]:
    """A float in [0, 1)."""

    def parse(text: str) -> float:
        value = _float(text)
        if not 0.0 <= value < 1.0:  # also rejects nan
            raise argparse.ArgumentTypeError(f"{what} must be in [0, 1) (got {text!r})")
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


def point3(text: str) -> tuple[float, float, float]:
    """X,Y,Z: three finite floats separated by commas."""
    parts = text.split(",")
    values = [_float(part.strip()) for part in parts]
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"must be three finite numbers X,Y,Z (got {text!r})")
    return (values[0], values[1], values[2])


SEED_LIMIT = 2**32  # numpy's and Optuna's seeds: 0 .. 2**32 - 1


def seed(text: str) -> int:
    """A random seed: an integer in [0, 2**32)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= value < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"a seed must be an integer from 0 to {SEED_LIMIT - 1} (got {value})")
    return value


positive_seconds = number(what="number of seconds")
non_negative_seconds = number(allow_zero=True, what="number of seconds")
duration_seconds = number(what="number of seconds", high=MAX_DURATION_S)  # simulated; 24 h at most
