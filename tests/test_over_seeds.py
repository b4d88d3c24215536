"""The statistics of `dexmpc eval --seeds`: seed lists, the Student-t interval, catching's pooled rate."""

from __future__ import annotations

import pytest

from dexmpc.runtime.over_seeds import mean_ci95, parse_seeds, summarize_episode, t_quantile_975
from dexmpc.tasks.catching import wilson_interval


@pytest.mark.parametrize(
    ("text", "seeds"),
    [("3", [3]), ("0-4", [0, 1, 2, 3, 4]), ("0,2,5", [0, 2, 5]), ("0-2, 7", [0, 1, 2, 7]), ("1,1-2", [1, 2])],
)
def test_parse_seeds(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["-1", "1.5", "3-1", "x", "", "0,", "0-2000"])
def test_parse_seeds_rejects(text):
    with pytest.raises(ValueError):
        parse_seeds(text)


@pytest.mark.parametrize(("df", "quantile"), [(1, 12.7062), (2, 4.3027), (4, 2.7764), (9, 2.2622), (30, 2.0423)])
def test_t_quantile_matches_the_tables(df, quantile):
    assert t_quantile_975(df) == pytest.approx(quantile, abs=1e-4)


def test_mean_ci95_of_known_values():
    # mean 3, sample sd sqrt(2.5), t(0.975, 4) = 2.776445: half-width 2.776445 * sqrt(2.5 / 5) = 1.963243
    stats = mean_ci95([1.0, 2.0, 3.0, 4.0, 5.0])
    assert stats["mean"] == 3.0 and stats["n"] == 5
    assert (stats["ci95_low"], stats["ci95_high"]) == pytest.approx((1.036757, 4.963243), abs=1e-5)


def test_mean_ci95_of_one_value_has_no_interval():
    assert mean_ci95([0.7]) == {"mean": 0.7, "ci95_low": None, "ci95_high": None, "n": 1}


def test_catching_pools_the_throws_with_the_wilson_interval():
    per_seed = {
        0: {"catch_success_rate": 0.8, "throws": 10.0, "catches": 8.0, "ci95_low": 0.5, "ci95_high": 0.9},
        1: {"catch_success_rate": 0.9, "throws": 10.0, "catches": 9.0, "ci95_low": 0.6, "ci95_high": 0.98},
    }
    rate = summarize_episode(per_seed)["catch_success_rate"]
    low, high = wilson_interval(17, 20)
    assert (rate["mean"], rate["ci95_low"], rate["ci95_high"], rate["n"], rate["method"]) == (
        0.85, low, high, 20, "wilson_pooled"
    )


def test_per_seed_intervals_are_not_averaged():
    per_seed = {s: {"catch_success_rate": 1.0, "throws": 1.0, "catches": 1.0, "ci95_low": 0.2} for s in (0, 1)}
    assert "ci95_low" not in summarize_episode(per_seed)
