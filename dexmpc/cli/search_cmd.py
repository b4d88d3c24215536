"""`dexmpc search`: cost-weight search (exhaustive grid, CMA-ES, TPE, random) over a search space.

    dexmpc search TASK [--space FILE] [--strategy grid|cmaes|tpe|random] [--budget N] [--duration S]
                       [--seeds N] [--workers N] [--ray ADDRESS] [--storage URL] [--study NAME]
                       [--out DIR] [--eval-timeout S] [--axis AXIS] [--task-option K=V] [--retry-failed]
                       [--planner ps|mppi|cem] [planner settings] [--first-seed N]
                       [plant and sensing flags, as on `dexmpc run`, --hand-params FILE among them]

Running the same command again resumes the search (see dexmpc.tuning.search).
"""

from __future__ import annotations

import argparse
import os
import sys
import tomllib
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from dexmpc.cli import EXIT_INTERRUPTED, PROG
from dexmpc.cli.argtypes import duration_seconds, integer, non_negative_seconds, seed
from dexmpc.cli.planner_args import add_planner_arguments, planner_overrides
from dexmpc.cli.plant_args import add_plant_arguments, plant_options
from dexmpc.runtime.spec import environment_record
from dexmpc.tasks.registry import get_task_class
from dexmpc.tuning.search import SearchInterrupted, SearchSettings, run_search
from dexmpc.tuning.space import default_space_path, load_space

STRATEGIES = ("grid", "cmaes", "tpe", "random")


def _task_option(text: str) -> tuple[str, object]:
    """KEY=VALUE, VALUE read as a TOML value (20 -> int, 0.5 -> float, anything else a string)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (got {text!r})")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.strip(), value


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    search = subparsers.add_parser(
        "search",
        help="search cost weights (exhaustive grid, CMA-ES, TPE, random); resumable",
        description=(
            "Search the task's cost weights over a search space: each evaluation runs the task with one "
            "weight combination and scores its metrics. Every finished evaluation is stored at once; "
            "running the same command again resumes. Outputs in --out: ranked.csv, ranked.md, "
            "best_weights.toml (for `dexmpc run TASK --weights`), scores.png and, for 2-D grids, heatmap.png."
        ),
        allow_abbrev=False,
    )
    search.add_argument("task", metavar="TASK", help="task name")
    search.add_argument(
        "--space", metavar="FILE", help="search space TOML (default: the task's shipped 121-point space)"
    )
    search.add_argument("--strategy", choices=STRATEGIES, default="grid", help="search strategy (default: grid)")
    search.add_argument(
        "--budget",
        metavar="N",
        type=integer(1),
        help="finished evaluations in the study (default: the whole grid; 30 for the optimisers)",
    )
    search.add_argument(
        "--duration",
        metavar="S",
        type=duration_seconds,
        default=60.0,
        help="simulated seconds per evaluation (default: 60)",
    )
    search.add_argument(
        "--seeds",
        metavar="N",
        type=integer(1),
        default=1,
        help="seeds per evaluation (--first-seed .. --first-seed + N - 1); metrics are averaged, then scored "
        "(default: 1)",
    )
    search.add_argument(
        "--first-seed",
        metavar="N",
        type=seed,
        default=0,
        help="the first seed of every evaluation, to keep the seed you report out of the tuning (default: 0)",
    )
    search.add_argument(
        "--workers",
        metavar="N",
        type=integer(1),
        help="evaluations at a time: local processes, one core each (default: CPU count; with --ray: cluster CPUs)",
    )
    search.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run evaluations as Ray tasks on the cluster at ADDRESS ('auto', 'local', host:port)",
    )
    search.add_argument(
        "--storage", metavar="URL", help="database URL for the study (default: sqlite:///OUT/search.db)"
    )
    search.add_argument("--study", metavar="NAME", help="study name (default: TASK-STRATEGY)")
    search.add_argument("--out", metavar="DIR", help="output folder (default: runs/search/STUDY)")
    search.add_argument(
        "--eval-timeout",
        metavar="S",
        type=non_negative_seconds,
        help="seconds before an evaluation is stopped and marked failed; 0: none (default: 120 + 5 x duration x seeds)",
    )
    search.add_argument("--axis", help="the task's axis option (rolling: +x -x +y -y +z -z; default: the task's)")
    search.add_argument(
        "--task-option",
        metavar="KEY=VALUE",
        type=_task_option,
        action="append",
        default=[],
        help="a task option, repeatable (e.g. --task-option throws=20 for catching)",
    )
    search.add_argument("--retry-failed", action="store_true", help="on resume, run failed evaluations again")
    search.add_argument("--sampler-seed", metavar="N", type=seed, default=0, help="seed of the sampler (default: 0)")
    add_planner_arguments(
        search,
        title="planner of every evaluation (default: the task's; a space's [planner.NAME] axes vary its "
        "parameters; see docs/planners.md)",
    )
    add_plant_arguments(search)
    search.set_defaults(func=run)
    return search


def _fmt_params(params: dict | None) -> str:
    if not params:
        return ""
    return ", ".join(f"{k}={v:.4g}" for k, v in params.items())


def _fmt_eta(seconds: float | None) -> str:
    if seconds is None:
        return "--:--"
    seconds = round(seconds)
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


def _best_text(p) -> str:
    if p.best_score is None:
        return "best: -"
    return f"best {p.best_score:.4g} ({_fmt_params(p.best_params)})"


def run(args: argparse.Namespace) -> int:
    task_cls = get_task_class(args.task)  # the registry's error for an unknown task
    space_path = Path(args.space) if args.space else default_space_path(args.task)
    space = load_space(space_path, task_cls.default_cost, task=args.task)
    study = args.study or f"{args.task}-{args.strategy}"
    out = Path(args.out) if args.out else Path("runs") / "search" / study
    workers = args.workers or (None if args.ray else (os.cpu_count() or 1))  # Ray: the cluster's CPUs
    settings = SearchSettings(
        task=args.task,
        space=space,
        strategy=args.strategy,
        budget=args.budget,
        duration=args.duration,
        seeds=args.seeds,
        workers=workers,
        ray=args.ray,
        storage=args.storage,
        study=study,
        out=out,
        eval_timeout=args.eval_timeout,
        axis=args.axis,
        task_options=dict(args.task_option),
        retry_failed=args.retry_failed,
        seed=args.sampler_seed,
        planner=planner_overrides(args),
        first_seed=args.first_seed,
        # a twin plant, the paper's sensing, a calibrated model: tuning where the controller will run
        environment=environment_record(**plant_options(args)),
    )

    stderr = Console(stderr=True)
    live = stderr.is_terminal
    bar = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("ETA {task.fields[eta]}"),
        TimeElapsedColumn(),
        TextColumn("{task.fields[best]}"),
        console=stderr,
        transient=False,
        disable=not live,
    )
    handle = None

    def on_start(info: dict) -> None:
        nonlocal handle
        resumed = f", resuming ({info['finished_before']} finished" if info["finished_before"] else ""
        if resumed:
            resumed += f", {info['requeued']} interrupted re-queued)" if info["requeued"] else ")"
        where = info.get("executor") or "nothing left to run"
        print(
            f"{PROG}: search {info['study']} ({info['strategy']}, {info['total']} evaluations{resumed}) "
            f"on {where}; storage {info['storage']}",
            file=sys.stderr,
        )
        handle = bar.add_task(args.task, total=info["total"], completed=info["finished_before"], eta="--:--", best="")

    def on_progress(p) -> None:
        if handle is not None:
            failed = f" [red]{p.failed} failed[/red]" if p.failed else ""
            bar.update(handle, completed=p.finished, eta=_fmt_eta(p.eta_s), best=_best_text(p) + failed)
        if not live and p.last is not None:
            last = p.last
            what = f"score {last['score']:.4g}" if "score" in last else f"FAILED: {last.get('error')}"
            print(
                f"[{p.finished}/{p.total}] trial {last['trial']} {_fmt_params(last['params'])}: {what} "
                f"({last['wall_s']:.0f} s); {_best_text(p)}; ETA {_fmt_eta(p.eta_s)}",
                file=sys.stderr,
                flush=True,
            )

    try:
        with bar:
            summary = run_search(settings, on_progress=on_progress, on_start=on_start)
    except SearchInterrupted as stop:
        s = stop.summary
        print(
            f"{PROG}: search interrupted: {s['finished']}/{s['total']} finished and stored; "
            f"run the same command to resume (outputs in {out})",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    _print_summary(summary, Console())
    return 0


def _print_summary(s: dict, console: Console) -> None:
    table = Table(show_header=False, title=f"search {s['study']}")
    table.add_column("key")
    table.add_column("value")
    table.add_row("finished", f"{s['finished']}/{s['total']} ({s['failed']} failed; {s['ran_now']} run now)")
    table.add_row("wall time (this run)", f"{s['session_wall_s']:.1f} s")
    best = s.get("best")
    if best:
        table.add_row("best score", f"{best['score']:.4g} (trial {best['trial']})")
        table.add_row("best weights", _fmt_params(best["params"]))
        metrics = best.get("metrics") or {}
        table.add_row("best metrics", ", ".join(f"{k}={v:.4g}" for k, v in metrics.items() if isinstance(v, float)))
    for name, path in s["outputs"].items():
        table.add_row(name, path)
    console.print(table)
