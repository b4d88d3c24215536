"""dexmpc.planners.spline against values computed by hand (arithmetic in the comments)."""

from __future__ import annotations

import numpy as np
import pytest

from dexmpc.planners.spline import ORDERS, evaluate


def _scalar(knot_times, values, times, order):
    """Evaluate a one-actuator spline: values (S,) -> (len(times),)."""
    knots = np.asarray(values, dtype=float)[:, None]
    return evaluate(np.asarray(knot_times, dtype=float), knots, np.asarray(times, dtype=float), order)[:, 0]


# ---------------------------------------------------------------- order 0


def test_zero_order_hold_picks_last_knot_at_or_before_t():
    # knots 10, 20, 30 at t = 0, 0.1, 0.2
    #   t = 0     -> at knot 0          -> 10
    #   t = 0.05  -> after knot 0       -> 10
    #   t = 0.1   -> exactly at knot 1  -> 20 (the knot at t counts as "before")
    #   t = 0.199 -> still after knot 1 -> 20
    #   t = 0.2   -> at the last knot   -> 30
    got = _scalar([0.0, 0.1, 0.2], [10.0, 20.0, 30.0], [0.0, 0.05, 0.1, 0.199, 0.2], 0)
    np.testing.assert_array_equal(got, [10.0, 10.0, 20.0, 20.0, 30.0])


# ---------------------------------------------------------------- order 1


def test_linear_interpolation_midpoints_on_uneven_knots():
    # knots 0, 2, -1 at t = 0, 1, 3 (uneven spacing)
    #   t = 0.5: midpoint of (0, 2)           -> 1
    #   t = 1.0: the knot                     -> 2
    #   t = 2.0: midpoint of (2, -1)          -> 0.5
    #   t = 2.5: 3/4 of the way from 2 to -1  -> 2 + 0.75 * (-3) = -0.25
    got = _scalar([0.0, 1.0, 3.0], [0.0, 2.0, -1.0], [0.5, 1.0, 2.0, 2.5], 1)
    np.testing.assert_allclose(got, [1.0, 2.0, 0.5, -0.25], rtol=0, atol=1e-12)


# ---------------------------------------------------------------- order 2


def test_quadratic_reproduces_an_exact_quadratic():
    # knots of f(t) = t^2 at t = 0, 1, 2: the Lagrange quadratic through them is t^2 itself,
    # f(0.5) = 0.25, f(1.5) = 2.25 (last segment, built from the same three knots), f(1) = 1.
    got = _scalar([0.0, 1.0, 2.0], [0.0, 1.0, 4.0], [0.5, 1.0, 1.5], 2)
    np.testing.assert_allclose(got, [0.25, 1.0, 2.25], rtol=0, atol=1e-12)


def test_quadratic_uses_next_knot_and_previous_knot_at_the_end():
    # knots 0, 0, 0, 1 at t = 0, 1, 2, 3
    #   t = 0.5 (segment [0,1]) uses knots at 0, 1, 2 = (0, 0, 0)          -> 0
    #   t = 1.5 (segment [1,2]) uses knots at 1, 2, 3 = (0, 0, 1):
    #       l_c(1.5) = (1.5-1)(1.5-2) / ((3-1)(3-2)) = 0.5 * -0.5 / 2 = -0.125 -> -0.125
    #   t = 2.5 (last segment [2,3]) uses the previous knot: 1, 2, 3 = (0, 0, 1):
    #       l_c(2.5) = (2.5-1)(2.5-2) / 2 = 1.5 * 0.5 / 2 = 0.375           -> 0.375
    got = _scalar([0.0, 1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0], [0.5, 1.5, 2.5], 2)
    np.testing.assert_allclose(got, [0.0, -0.125, 0.375], rtol=0, atol=1e-12)


def test_quadratic_and_cubic_with_two_knots_fall_back_to_linear():
    # two knots 1 -> 3 on t = 0..2: the midpoint t = 1 is 2, t = 0.5 is 1.5
    for order in (2, 3):
        got = _scalar([0.0, 2.0], [1.0, 3.0], [0.5, 1.0], order)
        np.testing.assert_allclose(got, [1.5, 2.0], rtol=0, atol=1e-12)


# ---------------------------------------------------------------- order 3


def test_cubic_hermite_reproduces_a_linear_function_exactly():
    # f(t) = 3 - 2 t on uneven knots: finite-difference slopes are all exactly -2, and the cubic
    # Hermite with exact end values and slopes of a line is that line.
    knot_times = np.array([0.0, 0.5, 2.0, 2.5])
    times = np.linspace(0.0, 2.5, 26)
    got = _scalar(knot_times, 3.0 - 2.0 * knot_times, times, 3)
    np.testing.assert_allclose(got, 3.0 - 2.0 * times, rtol=0, atol=1e-12)


def test_cubic_hermite_hits_the_knots_exactly():
    rng = np.random.default_rng(3)
    knot_times = np.array([0.0, 0.1, 0.25, 0.3, 0.5])
    values = rng.normal(size=5)
    got = _scalar(knot_times, values, knot_times, 3)
    np.testing.assert_allclose(got, values, rtol=0, atol=1e-12)


def test_cubic_hermite_catmull_rom_values_by_hand():
    # knots 0, 1, 0 at t = 0, 1, 2. np.gradient slopes: m0 = (1-0)/1 = 1 (one-sided),
    # m1 = (0-0)/2 = 0 (central), m2 = (0-1)/1 = -1.
    # At u = 0.5 the Hermite basis is h00 = 0.5, h10 = 0.125, h01 = 0.5, h11 = -0.125 (h = 1):
    #   t = 0.5: 0.5*0 + 0.125*1 + 0.5*1 + (-0.125)*0 = 0.625
    #   t = 1.5: 0.5*1 + 0.125*0 + 0.5*0 + (-0.125)*(-1) = 0.625
    got = _scalar([0.0, 1.0, 2.0], [0.0, 1.0, 0.0], [0.5, 1.5], 3)
    np.testing.assert_allclose(got, [0.625, 0.625], rtol=0, atol=1e-12)


def test_cubic_on_a_quadratic_is_exact_inside_and_one_sided_at_the_ends():
    # f = t^2 at t = 0, 1, 2, 3: interior slopes are exact (central differences: (4-0)/2 = 2,
    # (9-1)/2 = 4), so the middle segment is t^2 exactly: f(1.5) = 2.25.
    # The first segment has the one-sided slope m0 = (1-0)/1 = 1 (true 0), m1 = 2:
    #   f(0.5) = 0.5*0 + 0.125*1 + 0.5*1 + (-0.125)*2 = 0.375 (not 0.25).
    got = _scalar([0.0, 1.0, 2.0, 3.0], [0.0, 1.0, 4.0, 9.0], [1.5, 0.5], 3)
    np.testing.assert_allclose(got, [2.25, 0.375], rtol=0, atol=1e-12)


# ---------------------------------------------------------------- every order


@pytest.mark.parametrize("order", ORDERS)
def test_outside_the_knot_range_holds_the_end_values(order):
    # knots 5, 7, 6 at t = 1, 2, 3: before t=1 -> 5, after t=3 -> 6
    got = _scalar([1.0, 2.0, 3.0], [5.0, 7.0, 6.0], [-10.0, 0.999, 3.001, 100.0], order)
    np.testing.assert_allclose(got, [5.0, 5.0, 6.0, 6.0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_single_knot_is_held(order):
    got = _scalar([0.4], [2.5], [0.0, 0.4, 9.0], order)
    np.testing.assert_array_equal(got, [2.5, 2.5, 2.5])


@pytest.mark.parametrize("order", ORDERS)
def test_batch_shapes_and_per_candidate_independence(order):
    k, s, nu, t = 4, 5, 3, 7
    rng = np.random.default_rng(order)
    knot_times = np.linspace(0.0, 0.25, s)
    knots = rng.normal(size=(k, s, nu))
    times = np.linspace(-0.05, 0.3, t)
    out = evaluate(knot_times, knots, times, order)
    assert out.shape == (k, t, nu)
    # each candidate and actuator is its own scalar spline
    for kk in range(k):
        for j in range(nu):
            np.testing.assert_allclose(out[kk, :, j], _scalar(knot_times, knots[kk, :, j], times, order), atol=1e-12)
    # and an unbatched (S, nu) knot array gives (T, nu)
    assert evaluate(knot_times, knots[0], times, order).shape == (t, nu)


@pytest.mark.parametrize("order", [-1, 4, 7])
def test_bad_order_raises(order):
    with pytest.raises(ValueError, match="spline order"):
        evaluate(np.array([0.0, 1.0]), np.zeros((2, 1)), np.array([0.5]), order)
