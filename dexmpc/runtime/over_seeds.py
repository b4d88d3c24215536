"""Statistics over seeds for `dexmpc eval --seeds`: which seeds, and each metric's mean with a 95 % interval.

Continuous metrics get a Student-t interval on the mean over the seeds (one value per seed, n - 1
degrees of freedom). Catching's success rate pools the throws of all seeds (successes / throws)
and keeps the task's Wilson interval: the throws, not the seeds, are the independent trials.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache

import numpy as np

from dexmpc.tasks.catching import wilson_interval

SEED_SEPARATOR = "@s"  # episode names with more than one seed: rolling_+x@s1
POOLED_RATES: dict[str, tuple[str, str]] = {"catch_success_rate": ("catches", "throws")}  # rate: (successes, trials)
MAX_SEEDS = 1000
PER_SEED_ONLY = frozenset({"ci95_low", "ci95_high", "duration_s"})  # an episode's own interval, its length


def parse_seeds(text: str) -> list[int]:
    """``"3"`` -> [3], ``"0-4"`` -> [0, 1, 2, 3, 4], ``"0,2,5"`` -> [0, 2, 5] (ranges and lists mix:
    ``"0-2,7"``); duplicates dropped, order kept. ValueError (one line) for anything else."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        low, dash, high = part.partition("-")
        if not (low.isdigit() and (not dash or high.isdigit())):
            raise ValueError(f"seeds are non-negative integers, a range A-B or a comma-separated list (got {text!r})")
        first, last = int(low), int(high) if dash else int(low)
        if last < first:
            raise ValueError(f"empty seed range {part!r}: the end is below the start")
        if last - first >= MAX_SEEDS:
            raise ValueError(f"at most {MAX_SEEDS} seeds (got {part!r})")
        seeds.extend(range(first, last + 1))
    seeds = list(dict.fromkeys(seeds))
    if len(seeds) > MAX_SEEDS:
        raise ValueError(f"at most {MAX_SEEDS} seeds (got {len(seeds)})")
    return seeds


def seeded_name(name: str, seed: int) -> str:
    return f"{name}{SEED_SEPARATOR}{seed}"


@lru_cache(maxsize=64)
def t_quantile_975(df: int) -> float:
    """The 97.5 % quantile of Student's t with `df` degrees of freedom (two-sided 95 %): bisection on
    the CDF, integrated with Simpson's rule (no SciPy needed; accurate to about 1e-7)."""
    if df < 1:
        raise ValueError("a t interval needs at least 2 values")
    log_norm = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)

    def upper_tail(t: float) -> float:  # P(T > t) for t >= 0
        x = np.linspace(0.0, t, 4001)
        pdf = np.exp(log_norm - (df + 1) / 2 * np.log1p(x * x / df))
        simpson = (pdf[0] + pdf[-1] + 4 * pdf[1:-1:2].sum() + 2 * pdf[2:-1:2].sum()) * (x[1] - x[0]) / 3
        return 0.5 - float(simpson)

    low, high = 0.0, 64.0  # df = 1 needs 12.71
    for _ in range(60):
        mid = (low + high) / 2
        low, high = (mid, high) if upper_tail(mid) > 0.025 else (low, mid)
    return (low + high) / 2


def mean_ci95(values: Sequence[float]) -> dict:
    """Mean of `values` and its 95 % Student-t interval; {"mean", "ci95_low", "ci95_high", "n"}.
    One value: no interval (None)."""
    x = np.asarray(values, dtype=float)
    n = int(x.size)
    if n == 0:
        return {"mean": None, "ci95_low": None, "ci95_high": None, "n": 0}
    mean = float(x.mean())
    if n == 1:
        return {"mean": mean, "ci95_low": None, "ci95_high": None, "n": 1}
    half = t_quantile_975(n - 1) * float(x.std(ddof=1)) / math.sqrt(n)
    return {"mean": mean, "ci95_low": mean - half, "ci95_high": mean + half, "n": n}


def pooled_rate(successes: Sequence[float], trials: Sequence[float]) -> dict:
    """Successes over trials pooled across seeds with the Wilson interval catching uses."""
    k, n = round(sum(successes)), round(sum(trials))
    low, high = wilson_interval(k, n)
    return {"mean": k / n if n else 0.0, "ci95_low": low, "ci95_high": high, "n": n}


def summarize_episode(per_seed: Mapping[int, Mapping[str, float]]) -> dict[str, dict]:
    """{seed: an episode's metrics} -> {metric: {"mean", "ci95_low", "ci95_high", "n", "method",
    "values": {seed: value}}} over the metrics every seed has (n counts seeds, or for a pooled rate
    the trials)."""
    if not per_seed:
        return {}
    names = [m for m in next(iter(per_seed.values())) if m not in PER_SEED_ONLY]
    summary: dict[str, dict] = {}
    for metric in names:
        values = {seed: metrics.get(metric) for seed, metrics in per_seed.items()}
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values.values()):
            continue
        pooled = POOLED_RATES.get(metric)
        if pooled and all(set(pooled) <= set(m) for m in per_seed.values()):
            stats = pooled_rate([m[pooled[0]] for m in per_seed.values()], [m[pooled[1]] for m in per_seed.values()])
            method = "wilson_pooled"
        else:
            stats = mean_ci95(list(values.values()))
            method = "student_t"
        summary[metric] = {**stats, "method": method, "values": {str(s): float(v) for s, v in values.items()}}
    return summary


def summarize(
    episodes: Mapping[str, Sequence[tuple[int, Mapping | None]]],
) -> dict[str, dict]:
    """{episode name: [(seed, its run result or failure or None), ...]} -> {episode name: {"task",
    "seeds" (finished), "failed_seeds", "metrics": summarize_episode(...)}}."""
    out: dict[str, dict] = {}
    for name, entries in episodes.items():
        finished = {s: e for s, e in entries if e is not None and "error" not in e and e.get("metrics")}
        task = next((e.get("task") for _s, e in entries if e), None)
        out[name] = {
            "task": task,
            "seeds": sorted(finished),
            "failed_seeds": sorted(s for s, e in entries if e is not None and s not in finished),
            "metrics": summarize_episode({s: e["metrics"] for s, e in sorted(finished.items())}),
        }
    return out


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.4g}"


def summary_markdown(summary: Mapping[str, dict], seeds: Sequence[int], paper: Callable[[str], str]) -> str:
    """A results.md section: one row per episode and metric, a column per statistic, the paper's
    figure (`paper(episode name)`) on each episode's first row."""
    lines = [
        f"## Over seeds {', '.join(map(str, seeds))}",
        "",
        "Mean over the seeds with its 95 % interval: Student-t on the mean (n = seeds) for every metric "
        "but catching's success rate, which pools the throws of all seeds (n = throws) with the Wilson "
        "interval. Per-seed values are in summary.json.",
        "",
        "| Episode | Metric | Mean | 95 % low | 95 % high | n | Paper (sim, optimal weights) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, entry in summary.items():
        if not entry["metrics"]:
            lines.append(f"| {name} | no finished seed | - | - | - | 0 | {paper(name)} |")
            continue
        for i, (metric, stats) in enumerate(entry["metrics"].items()):
            lines.append(
                f"| {name if i == 0 else ''} | {metric} | {_cell(stats['mean'])} | {_cell(stats['ci95_low'])} | "
                f"{_cell(stats['ci95_high'])} | {stats['n']} | {paper(name) if i == 0 else ''} |"
            )
        if entry["failed_seeds"]:
            lines.append(f"| {name} | failed seeds: {', '.join(map(str, entry['failed_seeds']))} | | | | | |")
    return "\n".join(lines) + "\n"
