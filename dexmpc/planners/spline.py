"""Control splines: S knots (times, values) evaluated at query times, vectorised over candidates.

Orders: 0 zero-order hold (value of the last knot at or before t), 1 piecewise linear,
2 piecewise quadratic (Lagrange through the knot pair bracketing t and the next knot; the last
segment uses the previous knot), 3 cubic Hermite with finite-difference (Catmull-Rom style)
slopes. Outside [t_0, t_{S-1}] every order holds the end value.
"""

from __future__ import annotations

import numpy as np

ORDERS = (0, 1, 2, 3)


def evaluate(knot_times: np.ndarray, knots: np.ndarray, times: np.ndarray, order: int) -> np.ndarray:
    """knots (..., S, nu) at knot_times (S,) -> values (..., len(times), nu)."""
    if order not in ORDERS:
        raise ValueError(f"spline order must be one of {ORDERS}, got {order}")
    knot_times = np.asarray(knot_times, dtype=float)
    times = np.asarray(times, dtype=float)
    s = knot_times.size
    t = np.clip(times, knot_times[0], knot_times[-1])
    if s == 1:
        return np.repeat(knots[..., :1, :], times.size, axis=-2)
    # segment index i with t_i <= t < t_{i+1} (the last knot belongs to the last segment)
    i = np.clip(np.searchsorted(knot_times, t, side="right") - 1, 0, s - 2)
    if order == 0:
        idx = np.where(t >= knot_times[-1], s - 1, i)
        return knots[..., idx, :]
    t0, t1 = knot_times[i], knot_times[i + 1]
    u = ((t - t0) / (t1 - t0))[:, None]
    p0, p1 = knots[..., i, :], knots[..., i + 1, :]
    if order == 1 or s == 2:
        return p0 + u * (p1 - p0)
    if order == 2:
        # three knots a < b < c: the bracketing pair and the next one (or the previous at the end)
        a = np.where(i + 2 < s, i, i - 1)
        ta, tb, tc = knot_times[a], knot_times[a + 1], knot_times[a + 2]
        la = ((t - tb) * (t - tc) / ((ta - tb) * (ta - tc)))[:, None]
        lb = ((t - ta) * (t - tc) / ((tb - ta) * (tb - tc)))[:, None]
        lc = ((t - ta) * (t - tb) / ((tc - ta) * (tc - tb)))[:, None]
        return la * knots[..., a, :] + lb * knots[..., a + 1, :] + lc * knots[..., a + 2, :]
    # order 3: cubic Hermite, slopes by finite differences (one-sided at the ends)
    slopes = np.gradient(knots, knot_times, axis=-2)
    h = (t1 - t0)[:, None]
    m0, m1 = slopes[..., i, :], slopes[..., i + 1, :]
    u2, u3 = u * u, u * u * u
    return (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * h * m0 + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * h * m1
