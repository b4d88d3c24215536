"""Plots of a finished episode (matplotlib, Agg: no display needed), from plain arrays.

* `plot_ball_height`: the ball's height above the palm's resting point over time (flipping), with
  the target height, the flip-detection threshold and the drops.
* `plot_rotation`: the ball's rotation angle about each rolling episode's target axis over time
  (`rotation_angle` integrates the angular velocity about that axis), beside the desired 1 rad/s.
* `plot_term_costs`: the chosen plan's cost per term over time, one line per term that is ever
  non-zero (`term_cost_series` turns `EpisodeLog.term_costs` into arrays).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from dexmpc.runtime.outputs import save_figure_atomic


def _figure(width: float = 8.0, height: float = 4.5):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | Path) -> Path:
    fig.tight_layout()
    return save_figure_atomic(fig, path)  # never half a PNG


def rotation_angle(times: Sequence[float] | np.ndarray, omega: Sequence[float] | np.ndarray) -> np.ndarray:
    """Cumulative angle (rad) of an angular velocity `omega` (rad/s) sampled at `times`, by the
    trapezoidal rule; 0 at the first sample."""
    t = np.asarray(times, dtype=float)
    w = np.asarray(omega, dtype=float)
    if len(t) == 0:
        return np.zeros(0)
    steps = 0.5 * (w[1:] + w[:-1]) * np.diff(t)
    return np.concatenate([[0.0], np.cumsum(steps)])


def term_cost_series(term_costs: Sequence[Mapping[str, float]]) -> dict[str, np.ndarray]:
    """Per-step cost dicts -> {term: costs over time}, only the terms that are ever non-zero
    (a step without a breakdown counts as 0 for every term)."""
    names: list[str] = []
    for step in term_costs:
        names.extend(name for name in step if name not in names)
    series = {name: np.array([float(step.get(name, 0.0)) for step in term_costs]) for name in names}
    return {name: values for name, values in series.items() if np.any(values != 0.0)}


def plot_ball_height(
    path: str | Path,
    times: Sequence[float] | np.ndarray,
    heights: Sequence[float] | np.ndarray,
    *,
    title: str = "ball height",
    target: float | None = None,
    leave_height: float | None = None,
    drop_times: Sequence[float] = (),
) -> Path:
    """Ball height above the palm's resting point (cm) over time."""
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(np.asarray(times), 100.0 * np.asarray(heights), lw=1.0, label="ball height")
    if target is not None:
        ax.axhline(100.0 * target, color="C2", ls="--", lw=1.0, label=f"target {100 * target:.3g} cm")
    if leave_height is not None:
        ax.axhline(100.0 * leave_height, color="0.5", ls=":", lw=1.0, label="left the palm")
    for i, t in enumerate(drop_times):
        ax.axvline(t, color="C3", lw=0.8, alpha=0.7, label="drop" if i == 0 else None)
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("height above the palm (cm)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


def plot_rotation(
    path: str | Path,
    series: Mapping[str, tuple[np.ndarray, np.ndarray]],
    *,
    desired_speed: float | None = 1.0,
    title: str = "ball rotation about the target axis",
) -> Path:
    """One line per episode: {label: (times, angle in rad)}; a dashed line at `desired_speed`."""
    fig = _figure()
    ax = fig.add_subplot()
    t_max = 0.0
    for label, (times, angle) in series.items():
        times = np.asarray(times)
        ax.plot(times, np.asarray(angle), lw=1.2, label=label)
        if len(times):
            t_max = max(t_max, float(times[-1]))
    if desired_speed is not None and t_max > 0:
        ax.plot(
            [0.0, t_max], [0.0, desired_speed * t_max], color="k", ls="--", lw=1.0, label=f"{desired_speed:g} rad/s"
        )
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("rotation angle (rad)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    return _save(fig, path)


def plot_term_costs(
    path: str | Path,
    times: Sequence[float] | np.ndarray,
    terms: Mapping[str, np.ndarray],
    *,
    title: str = "cost per term",
) -> Path:
    """The chosen plan's cost per term over time (symmetric log scale: terms differ by orders of
    magnitude and a negative weight makes a term negative)."""
    fig = _figure()
    ax = fig.add_subplot()
    times = np.asarray(times)
    largest = 0.0
    for name, values in terms.items():
        values = np.asarray(values)
        ax.plot(times[: len(values)], values, lw=1.0, label=name)
        if len(values):
            largest = max(largest, float(np.max(np.abs(values))))
    if largest > 0:
        ax.set_yscale("symlog", linthresh=max(largest * 1e-4, 1e-12))
    else:
        ax.text(0.5, 0.5, "no non-zero cost term", transform=ax.transAxes, ha="center", va="center")
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("cost of the chosen plan")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if terms:
        ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


def plot_ball_predictions(
    path: str | Path,
    times: np.ndarray,
    observed: np.ndarray,
    windows: Sequence[tuple[np.ndarray, Mapping[str, np.ndarray]]],
    *,
    title: str = "",
) -> Path:
    """The observed ball position (hand frame, mm) over time, one panel per axis, with predicted
    windows drawn over it: `windows` holds (times, {label: (n, 3) predicted positions in m})."""
    fig = _figure(10.0, 7.0)
    axes = fig.subplots(3, 1, sharex=True)
    colours = {}
    for k, name in enumerate("xyz"):
        ax = axes[k]
        ax.plot(times, observed[:, k] * 1000.0, color="black", lw=1.0, label="observed" if k == 0 else None)
        for t, predictions in windows:
            for label, predicted in predictions.items():
                colour = colours.setdefault(label, f"C{len(colours)}")
                first = k == 0 and t is windows[0][0]
                ax.plot(t, predicted[:, k] * 1000.0, color=colour, lw=1.4, label=label if first else None)
        ax.set_ylabel(f"ball {name} (mm)")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    axes[0].legend(loc="upper right", fontsize=8)
    if title:
        axes[0].set_title(title)
    return _save(fig, path)
