"""The GUI's live plots (viser's uPlot): each cost term and the total over the last seconds, the
newest plan's cost terms over its horizon, and the planner's timing.

The control loop adds a sample per control step (`add`, cheap: appends to ring buffers); the view
thread sends the plots a few times a second (`refresh`).
"""

from __future__ import annotations

import collections
import itertools

import numpy as np

from dexmpc.cost.weights import TERM_NAMES

HISTORY_S = 10.0  # seconds of history shown
HISTORY_STEPS = 300  # samples kept: HISTORY_S at the 30 Hz control rate
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#000000")
TOTAL = "total"
TIMING_SERIES = ("plan ms", "iterations / step", "real-time factor")


def _series(labels: tuple[str, ...], x_label: str) -> tuple:
    from viser import uplot

    colours = itertools.cycle(PALETTE)
    lines = (uplot.Series(label=name, stroke=next(colours), width=1.5) for name in labels)
    return (uplot.Series(label=x_label), *lines)


class LivePlots:
    """Three uPlot panels in the current GUI folder of `gui` (a viser GuiApi)."""

    def __init__(self, gui: object) -> None:
        self.cost_labels = (*TERM_NAMES, TOTAL)
        self._samples: collections.deque[tuple[float, tuple[float, ...], float, float, float]] = (
            collections.deque(maxlen=HISTORY_STEPS)
        )
        empty = np.zeros(0)
        from viser import uplot

        seconds = {"x": uplot.Scale(time=False)}  # the x axis in seconds, not dates
        self.cost = gui.add_uplot(
            (empty,) * (1 + len(self.cost_labels)),
            _series(self.cost_labels, "t (s)"),
            title=f"cost terms, last {HISTORY_S:g} s",
            scales=seconds,
            aspect=1.4,
        )
        self.horizon = gui.add_uplot(
            (empty,) * (1 + len(self.cost_labels)),
            _series(self.cost_labels, "ahead (s)"),
            title="cost terms over the plan's horizon",
            scales=seconds,
            aspect=1.4,
        )
        self.timing = gui.add_uplot(
            (empty,) * (1 + len(TIMING_SERIES)),
            _series(TIMING_SERIES, "t (s)"),
            title="planner",
            scales=seconds,
            aspect=1.8,
        )

    def add(self, time: float, terms: dict[str, float], plan_s: float, iterations: float, rtf: float) -> None:
        """One control step's sample: its cost breakdown, the newest plan's time, iterations since
        the last step, the real-time factor."""
        values = tuple(float(terms.get(name, 0.0)) for name in TERM_NAMES)
        self._samples.append((time, values, 1e3 * plan_s, iterations, rtf))

    def clear(self) -> None:
        self._samples.clear()

    def refresh(self, horizon_terms: dict[str, np.ndarray], dt: float) -> None:
        """Send the history and the horizon (`horizon_terms`: (T,) per term, `dt` s apart)."""
        samples = list(self._samples)
        if samples:
            times = np.array([s[0] for s in samples])
            terms = np.array([s[1] for s in samples])
            self.cost.data = (times, *terms.T, terms.sum(axis=1))
            self.timing.data = (times, *np.array([s[2:] for s in samples]).T)
        if horizon_terms:
            steps = len(next(iter(horizon_terms.values())))
            per_step = np.array([horizon_terms.get(name, np.zeros(steps)) for name in TERM_NAMES])
            self.horizon.data = (np.arange(steps) * dt, *per_step, per_step.sum(axis=0))

    @property
    def samples(self) -> int:
        return len(self._samples)
