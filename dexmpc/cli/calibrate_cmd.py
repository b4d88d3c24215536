"""`dexmpc calibrate`: fit our model's parameters to run logs (docs/calibration.md).

    dexmpc calibrate LOG... --out params.toml [--holdout LOG...] [--window 0.25] [--trials N]
                     [--workers W] [--study FILE.db] [--plot PNG] [--params NAME,...]
                     [--parameters FILE] [--stride N] [--seed S] [--start PARAMS.toml] [--step F]

Running the same command again with the same --study resumes the fit.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from dexmpc.calibration.fit import (
    FitSettings,
    Parameter,
    Problem,
    fit,
    load_parameters,
    overrides,
    select_parameters,
    start_values,
)
from dexmpc.calibration.log import RunLog, load_log
from dexmpc.calibration.params import load_hand_params, write_hand_params
from dexmpc.cli import PROG
from dexmpc.cli.argtypes import integer, interval, seed
from dexmpc.cost.weights import ConfigError
from dexmpc.runtime.outputs import check_output_path

PLOT_WINDOWS = 8  # predicted windows drawn on the plot


def _names(text: str) -> list[str]:
    names = [part.strip() for part in text.split(",") if part.strip()]
    if not names:
        raise argparse.ArgumentTypeError("give parameter names, e.g. palm_tilt_deg,friction")
    return names


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    cal = subparsers.add_parser(
        "calibrate",
        help="fit our model's geometry and physics to run logs (dexmpc run --log)",
        description=(
            "Fit our hand model's parameters (palm tilt and offsets, knuckle and thumb-base positions, "
            "friction, ball mass, actuator gain, damping) so that replaying the logged commands from "
            "logged states predicts the observed ball; CMA-ES (Optuna). Writes a --hand-params file."
        ),
        allow_abbrev=False,
    )
    cal.add_argument("logs", metavar="LOG", nargs="+", help="run logs to fit (.npz from dexmpc run --log)")
    cal.add_argument("--out", metavar="PARAMS.toml", required=True, help="the fitted parameters (for --hand-params)")
    cal.add_argument("--holdout", metavar="LOG", nargs="+", default=[], help="logs only scored, not fitted")
    cal.add_argument(
        "--window",
        type=interval(gt=0.0, le=5.0, what="window in seconds"),
        default=0.25,
        help="prediction window in seconds (default: 0.25)",
    )
    cal.add_argument("--trials", type=integer(1, 100_000), default=60, help="CMA-ES trials in all (default: 60)")
    cal.add_argument("--workers", type=integer(1, 256), default=1, help="trials evaluated at once (default: 1)")
    cal.add_argument("--study", metavar="FILE.db", help="keep the study in this SQLite file (resumable)")
    cal.add_argument("--plot", metavar="PNG", help="predicted vs observed ball before and after")
    cal.add_argument(
        "--params", type=_names, help="parameters to fit, comma-separated (default: those marked in the table)"
    )
    cal.add_argument("--parameters", metavar="FILE", help="parameter table with bounds (default: the shipped one)")
    cal.add_argument("--stride", type=integer(1, 1000), default=2, help="a window every N logged steps (default: 2)")
    cal.add_argument("--seed", type=seed, default=0, help="the sampler's seed (default: 0)")
    cal.add_argument(
        "--start",
        metavar="PARAMS.toml",
        help="refine an earlier calibration: the fit starts at its values (the 'before'), and what it sets "
        "that is not fitted stays as it is (default: our drawing's model)",
    )
    cal.add_argument(
        "--step",
        type=interval(gt=0.0, le=1.0, what="fraction of a parameter's range"),
        help="CMA-ES's first step, a fraction of each parameter's range (default: 1/6); smaller refines "
        "a --start near the answer",
    )
    cal.set_defaults(func=run)
    return cal


def _errors(problem: Problem, params: list[Parameter], values: dict[str, float]) -> float | None:
    return problem.error_mm(params, values) if problem is not None else None


def run(args: argparse.Namespace) -> int:
    check_output_path(args.out, "parameters", (".toml",))
    check_output_path(args.plot, "plot", (".png",))
    check_output_path(args.study, "study", (".db",))
    table = load_parameters(args.parameters)
    start = load_hand_params(args.start) if args.start else None
    logs = [load_log(path) for path in args.logs]
    holdout = [load_log(path) for path in args.holdout]
    params = select_parameters(table, args.params, logs)
    before = start_values(params, start)  # ConfigError for a start outside the bounds, before any fit
    fit_problem = Problem(logs, args.window, args.stride, start)
    holdout_problem = Problem(holdout, args.window, args.stride, start) if holdout else None
    fingerprint = {
        "logs": [str(Path(p).resolve()) for p in args.logs],
        "window_s": args.window,
        "stride": args.stride,
        "params": {p.name: [p.low, p.high, p.log] for p in params},
    }
    if args.step is not None:  # another first step is another search (absent: studies made before it)
        fingerprint["step"] = args.step
    if start is not None:  # a study resumed with another start is another fit
        hand, physics = overrides(params, before, start)
        fingerprint["start"] = {
            "hand": {k: list(v) if isinstance(v, tuple) else v for k, v in hand.items()},
            "physics": physics,
        }
    storage = f"sqlite:///{Path(args.study).expanduser().resolve()}" if args.study else None
    settings = FitSettings(params, args.trials, args.workers, storage, args.seed, fingerprint, args.step)
    print(
        f"{PROG}: calibrating {', '.join(p.name for p in params)} on {fit_problem.window_count} windows "
        f"of {args.window:g} s from {len(logs)} log(s), {args.trials} trials",
        file=sys.stderr,
    )

    def on_trial(number: int, error: float) -> None:
        print(f"trial {number}: {error:.3f} mm", file=sys.stderr, flush=True)

    result = fit(fit_problem, settings, on_trial=on_trial)
    report = {
        "fit_before_mm": fit_problem.error_mm(params, before),
        "fit_after_mm": result.error_mm,
        "holdout_before_mm": _errors(holdout_problem, params, before),
        "holdout_after_mm": _errors(holdout_problem, params, result.values),
    }
    hand, physics = overrides(params, result.values, start)
    fit_table = {
        "window_s": args.window,
        "trials": result.trials,
        "logs": [str(p) for p in args.logs],
        "holdout": [str(p) for p in args.holdout],
        **({"start": str(args.start)} if args.start else {}),
        **({"step": args.step} if args.step is not None else {}),
        **{k: round(v, 4) for k, v in report.items() if v is not None},
    }
    write_hand_params(args.out, hand, physics, fit_table)
    if args.plot:
        _plot(args.plot, holdout_problem or fit_problem, params, before, result.values)
    _print_report(params, before, result.values, report, args, Console())
    return 0


def _plot(path: str, problem: Problem, params: list[Parameter], before: dict, after: dict) -> None:
    from dexmpc.media.plots import plot_ball_predictions

    windows = next(w for w in problem.windows if len(w.starts))
    log: RunLog = windows.log
    predicted = {"before": problem.predictions(params, before), "after": problem.predictions(params, after)}
    index = problem.windows.index(windows)
    # consecutive, non-overlapping windows from the log's middle: a few seconds one can read
    picks: list[int] = []
    for j in range(len(windows.starts) // 2, len(windows.starts)):
        if len(picks) == PLOT_WINDOWS:
            break
        if not picks or windows.starts[j] >= windows.starts[picks[-1]] + windows.steps:
            picks.append(j)
    drawn = []
    for j in picks:
        start = windows.starts[j]
        rows = np.concatenate([[start], windows.rows[j]])
        series = {}
        for label, per_log in predicted.items():
            series[label] = np.vstack([log.ball_pos[start], per_log[index][j]])
        drawn.append((log.time[rows], series))
    first, last = windows.starts[picks[0]], windows.rows[picks[-1]][-1]
    span = slice(max(0, first - 5), last + 5)
    try:
        plot_ball_predictions(
            path, log.time[span], log.ball_pos[span], drawn, title=f"{log.path.name}: {windows.steps}-step predictions"
        )
    except OSError as exc:
        raise ConfigError(f"cannot write plot {path}: {exc.strerror or exc}") from None


def _print_report(
    params: list[Parameter], before: dict, values: dict, report: dict, args: argparse.Namespace, console: Console
) -> None:
    table = Table(show_header=True, header_style="bold", title=f"calibration ({args.window:g}-s prediction error)")
    table.add_column("")
    table.add_column("before", justify="right")
    table.add_column("after", justify="right")
    table.add_row("fit logs (mm)", f"{report['fit_before_mm']:.3f}", f"{report['fit_after_mm']:.3f}")
    if report["holdout_before_mm"] is not None:
        table.add_row("held-out logs (mm)", f"{report['holdout_before_mm']:.3f}", f"{report['holdout_after_mm']:.3f}")
    table.add_section()
    for p in params:
        table.add_row(p.name, f"{before[p.name]:.4g}", f"{values[p.name]:.4g}")
    console.print(table)
    print(f"parameters: {args.out}")
    if args.plot:
        print(f"plot: {args.plot}")
