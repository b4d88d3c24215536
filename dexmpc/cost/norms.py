"""Norms n(r) as data: each maps residuals (..., d) to costs (...).

`quadratic` is the plain sum of squares, as the paper writes ||r||^2 (no factor 1/2).
The smooth norms take a scale p (metres, rad, ...): near zero they are quadratic-like, far from
zero they grow linearly, so one far-off term cannot swamp the others.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Norm = Callable[[np.ndarray, float], np.ndarray]


def quadratic(r: np.ndarray, p: float = 0.0) -> np.ndarray:
    return np.sum(r * r, axis=-1)


def l2(r: np.ndarray, p: float = 0.1) -> np.ndarray:
    """Smooth Euclidean norm sqrt(|r|^2 + p^2) - p."""
    return np.sqrt(np.sum(r * r, axis=-1) + p * p) - p


def smooth_abs(r: np.ndarray, p: float = 0.1) -> np.ndarray:
    """Sum of per-component sqrt(r_i^2 + p^2) - p."""
    return np.sum(np.sqrt(r * r + p * p) - p, axis=-1)


def absolute(r: np.ndarray, p: float = 0.0) -> np.ndarray:
    return np.sum(np.abs(r), axis=-1)


def pseudo_huber(r: np.ndarray, p: float = 0.02) -> np.ndarray:
    """2 p^2 (sqrt(1 + |r|^2 / p^2) - 1): equals |r|^2 near 0, 2 p |r| for |r| >> p."""
    return 2.0 * p * p * (np.sqrt(1.0 + np.sum(r * r, axis=-1) / (p * p)) - 1.0)


def quartic(r: np.ndarray, p: float = 0.02) -> np.ndarray:
    """(|r| / p)^4: negligible well inside p, a steep soft wall beyond it (keeps a ball in a palm)."""
    return (np.sum(r * r, axis=-1) / (p * p)) ** 2


def signed_quadratic(r: np.ndarray, p: float = 0.0) -> np.ndarray:
    """Per component r_i |r_i|: paired with a negative weight it rewards motion along +r_i."""
    return np.sum(r * np.abs(r), axis=-1)


# norms that divide by their scale p: p must be > 0
NORMS_NEEDING_POSITIVE_PARAM: frozenset[str] = frozenset({"pseudo_huber", "quartic"})

NORMS: dict[str, Norm] = {
    "quadratic": quadratic,
    "l2": l2,
    "smooth_abs": smooth_abs,
    "abs": absolute,
    "pseudo_huber": pseudo_huber,
    "quartic": quartic,
}
