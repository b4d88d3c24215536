"""A search's outputs, rebuilt from the study after every session:

- ``ranked.csv``: one row per finished evaluation (best score first, failures last): rank, trial id,
  state, each varied weight, the metrics, the score, wall and CPU seconds and, for failures, the reason.
- ``ranked.md``: the same as a Markdown table, with the search's settings and score formula.
- ``best_weights.toml``: the best evaluation's full weights, ready for ``dexmpc run TASK --weights``;
  for a search with planner settings or planner axes, also its ``[planner]`` table (the planner's
  name and the settings the search gave it).
- ``scores.png``: score per evaluation and the best so far; ``heatmap.png`` for a 2-D grid.

Each is written atomically (a temporary name renamed over it), so an interrupted write leaves the
previous version, never half a file.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from dexmpc.cost.weights import TERM_NAMES, ConfigError
from dexmpc.runtime.outputs import save_figure_atomic, toml_value, write_text_atomic
from dexmpc.tuning.score import ScoreFormula
from dexmpc.tuning.space import SearchSpace
from dexmpc.tuning.trials import finished_trials


def _rows(study: Any, space: SearchSpace, formula: ScoreFormula) -> tuple[list[dict], list[str]]:
    from optuna.trial import TrialState

    trials = finished_trials(study)
    complete = sorted((t for t in trials if t.state == TrialState.COMPLETE), key=lambda t: (-t.value, t.number))
    failed = sorted((t for t in trials if t.state != TrialState.COMPLETE), key=lambda t: t.number)
    metric_keys = list(formula.metrics)
    for t in trials:
        for key in t.user_attrs.get("metrics") or {}:
            if key not in metric_keys:
                metric_keys.append(key)
    rows = []
    for rank, t in enumerate([*complete, *failed], start=1):
        metrics = t.user_attrs.get("metrics") or {}
        row: dict = {"rank": rank if t.state == TrialState.COMPLETE else "", "trial": t.number, "state": t.state.name}
        for name in space.names:
            row[name] = t.params.get(name)
        for key in metric_keys:
            row[key] = metrics.get(key)
        row["score"] = t.value if t.state == TrialState.COMPLETE else None
        row["wall_s"] = t.user_attrs.get("wall_s")
        row["cpu_s"] = t.user_attrs.get("cpu_s")
        row["fail_reason"] = t.user_attrs.get("fail_reason", "") if t.state != TrialState.COMPLETE else ""
        rows.append(row)
    columns = ["rank", "trial", "state", *space.names, *metric_keys, "score", "wall_s", "cpu_s", "fail_reason"]
    return rows, columns


def _cell(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=columns)
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _cell(row.get(k)) for k in columns})
    write_text_atomic(path, text.getvalue())


def write_markdown(path: Path, rows: list[dict], columns: list[str], header: list[str]) -> None:
    md_columns = [c for c in columns if c not in ("state",)]
    lines = [*header, "", "| " + " | ".join(md_columns) + " |", "|" + "---|" * len(md_columns)]
    for row in rows:
        cells = [_cell(row.get(c)).replace("|", "/") for c in md_columns]
        lines.append("| " + " | ".join(cells) + " |")
    write_text_atomic(path, "\n".join(lines) + "\n")


def _seeds_text(settings: Any) -> str:
    first = getattr(settings, "first_seed", 0)
    if settings.seeds == 1:
        return f"seed {first}"
    return f"{settings.seeds} seeds ({first}-{first + settings.seeds - 1})"


def _environment_text(settings: Any) -> str:
    """Where the evaluations ran, in words ('' on our own model with full state)."""
    env = getattr(settings, "environment", None) or {}
    parts = []
    if "plant" in env:
        plant = env["plant"]
        parts.append(f"plant {plant['name']}" + (f" ({plant['model_path']})" if plant.get("model_path") else ""))
        if plant.get("perturb"):
            parts.append("perturb " + ",".join(f"{k}={v:g}" for k, v in plant["perturb"].items()))
    for key in ("feedback", "joint_feedback", "ball_offset", "hand_params"):
        if key in env:
            parts.append(f"{key.replace('_', ' ')} {env[key]}")
    return "; ".join(parts)


def write_best_weights(path: Path, trial: Any, settings: Any, formula: ScoreFormula) -> None:
    weights = trial.user_attrs.get("weights") or {}
    metrics = trial.user_attrs.get("metrics") or {}
    shown = ", ".join(f"{k} = {metrics[k]:.4g}" for k in formula.metrics if isinstance(metrics.get(k), int | float))
    lines = [
        f"# Best weights of a dexmpc search on task {settings.task!r} (strategy {settings.strategy}).",
        f"# Trial {trial.number}: score {trial.value:.4g} ({formula.formula}); {shown}",
        f"# {settings.duration:g} s per evaluation, {_seeds_text(settings)}. Norms keep the task's defaults.",
        *(f"# Tuned where: {text}" for text in [_environment_text(settings)] if text),
        f"# Use: dexmpc run {settings.task} --weights {path.name}",
        "",
        "[weights]",
    ]
    for name in TERM_NAMES:
        if name in weights:
            lines.append(f"{name} = {toml_value(weights[name], floats=True)}")
    planner = planner_table(trial)
    if planner:
        lines += ["", "[planner]", *(f"{key} = {toml_value(value)}" for key, value in planner.items())]
    write_text_atomic(path, "\n".join(lines) + "\n")


def planner_table(trial: Any) -> dict:
    """The [planner] table of a trial: the name of the planner it ran and the settings the search
    gave it (flags and planner axes); empty for a search of weights alone."""
    settings = dict(trial.user_attrs.get("planner_settings") or {})
    if not settings:
        return {}
    name = settings.pop("name", None) or (trial.user_attrs.get("planner") or {}).get("name")
    return {**({"name": name} if name else {}), **settings}


def _figure(width: float = 6.4, height: float = 4.8):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def plot_scores(path: Path, study: Any, title: str) -> None:
    from optuna.trial import TrialState

    trials = sorted((t for t in finished_trials(study) if t.state == TrialState.COMPLETE), key=lambda t: t.number)
    fig = _figure()
    ax = fig.add_subplot()
    xs = list(range(1, len(trials) + 1))
    ys = [t.value for t in trials]
    best, running = -math.inf, []
    for y in ys:
        best = max(best, y)
        running.append(best)
    ax.scatter(xs, ys, s=14, label="evaluation")
    ax.step(xs, running, where="post", color="C3", label="best so far")
    ax.set_xlabel("evaluation (in trial order)")
    ax.set_ylabel("score")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    save_figure_atomic(fig, path)


def plot_heatmap(path: Path, study: Any, space: SearchSpace, title: str) -> None:
    from optuna.trial import TrialState

    (ax_y, ax_x) = space.axes  # rows: the first axis, columns: the second
    ys, xs = list(ax_y.values or ()), list(ax_x.values or ())
    grid = np.full((len(ys), len(xs)), np.nan)
    for t in finished_trials(study):
        if t.state != TrialState.COMPLETE:
            continue
        try:
            i, j = ys.index(float(t.params[ax_y.name])), xs.index(float(t.params[ax_x.name]))
        except (KeyError, ValueError):
            continue
        grid[i, j] = t.value if math.isnan(grid[i, j]) else max(grid[i, j], t.value)
    fig = _figure(7.5, 6.0)
    ax = fig.add_subplot()
    image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
    fig.colorbar(image, ax=ax, label="score")
    ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs], rotation=45)
    ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
    ax.set_xlabel(ax_x.name)
    ax.set_ylabel(ax_y.name)
    if np.isfinite(grid).any():
        i, j = np.unravel_index(np.nanargmax(grid), grid.shape)
        ax.plot(j, i, marker="*", color="red", markersize=14, label=f"best {grid[i, j]:.3g}")
        ax.legend(loc="upper right")
    ax.set_title(title)
    fig.tight_layout()
    save_figure_atomic(fig, path)


def write_reports(study: Any, space: SearchSpace, settings: Any, out: Path, formula: ScoreFormula) -> dict[str, Path]:
    """Write every output into `out`; returns {name: path} of those written."""
    from optuna.trial import TrialState

    rows, columns = _rows(study, space, formula)
    paths = {"csv": out / "ranked.csv", "md": out / "ranked.md"}
    complete = [t for t in finished_trials(study) if t.state == TrialState.COMPLETE]
    header = [
        f"# Search `{study.study_name}`: task {settings.task}, strategy {settings.strategy}",
        "",
        f"- score = {formula.formula} (higher is better)",
        f"- {settings.duration:g} s simulated per evaluation, {_seeds_text(settings)}; "
        f"{len(complete)} complete, {len(rows) - len(complete)} failed",
        *(f"- evaluated on: {text} (lock-step)" for text in [_environment_text(settings)] if text),
        f"- varied: {', '.join(space.names)}; every other weight is the task's default",
    ]
    if settings.planner:
        header.append(f"- planner: {', '.join(f'{k} = {v}' for k, v in settings.planner.items())} over the task's")
    try:
        write_csv(paths["csv"], rows, columns)
        write_markdown(paths["md"], rows, columns, header)
        if complete:
            best = max(complete, key=lambda t: (t.value, -t.number))
            paths["best_weights"] = out / "best_weights.toml"
            write_best_weights(paths["best_weights"], best, settings, formula)
            title = f"{settings.task} {settings.strategy}: {settings.duration:g} s per evaluation"
            paths["scores_plot"] = out / "scores.png"
            plot_scores(paths["scores_plot"], study, title)
            if settings.strategy == "grid" and len(space.axes) == 2:
                paths["heatmap"] = out / "heatmap.png"
                plot_heatmap(paths["heatmap"], study, space, title)
    except OSError as exc:
        raise ConfigError(f"cannot write the search outputs in {out}: {exc.strerror or exc}") from None
    return paths
