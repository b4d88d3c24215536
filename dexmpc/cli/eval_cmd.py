"""`dexmpc eval`: run every task with its default (or given) weights and compare with the paper.

    dexmpc eval [--tasks rolling,flipping,flipping_arm,catching] [--duration 600] [--seeds 0 | 0-4 | 0,2,5]
                [--out DIR] [--workers N] [--weights TASK=FILE ...] [--throws 100]
                [--realtime] [--planner ps|mppi|cem] [planner settings]

Outputs in --out (see dexmpc.runtime.evaluate): results.json, eval.json, results.md and PNG plots; with
more than one seed also summary.json (each metric's mean and 95 % interval over the seeds).
Results are saved after every episode; `--resume` keeps the finished episodes of the same evaluation in
--out and runs the rest. Ctrl-C stops the running episodes, writes the finished ones' results and exits
with 130. Any
failed episode: the others' results are still written, each failure is listed on one line and the
exit status is 1.
"""

from __future__ import annotations

import argparse
import os
import sys

from rich.console import Console
from rich.table import Table

from dexmpc.cli import EXIT_FAILED, EXIT_INTERRUPTED, PROG
from dexmpc.cli.argtypes import duration_seconds, integer, seed_list
from dexmpc.cli.planner_args import add_planner_arguments, planner_overrides
from dexmpc.cli.plant_args import add_plant_arguments, plant_options
from dexmpc.cost.weights import ConfigError
from dexmpc.runtime.eval_resume import clear_series, finished_episodes, save_series
from dexmpc.runtime.evaluate import (
    DEFAULT_EVAL_DURATION_S,
    EVAL_TASKS,
    EvalOutcome,
    duration_text,
    machine_info,
    parse_tasks,
    parse_weights,
    plan_seeded_episodes,
    prepare_out,
    run_episodes,
    summary_cell,
    write_outputs,
    write_records,
)
from dexmpc.runtime.outputs import interrupts_held

DEFAULT_OUT = os.path.join("runs", "eval")


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "eval",
        help="run every task with its default weights and compare with the paper's Table III",
        description=(
            "Run each task with its default weights (or --weights TASK=FILE) in lock-step: rolling about all "
            "six axes (episodes rolling_+x ... rolling_-z), flipping, flipping on the arm, catching. Episodes run "
            "in parallel worker processes, one core each (--realtime: one at a time, on all cores). Writes to "
            "--out: results.json (each episode's `dexmpc run --json` object), eval.json (machine, timing), "
            "results.md (a table like the paper's Table III with the paper's numbers) and PNG plots."
        ),
        allow_abbrev=False,
    )
    parser.add_argument(
        "--tasks",
        default=",".join(EVAL_TASKS),
        help=f"comma-separated tasks (default: {','.join(EVAL_TASKS)})",
    )
    parser.add_argument(
        "--duration",
        metavar="S",
        type=duration_seconds,
        help=f"simulated seconds per episode (default: {DEFAULT_EVAL_DURATION_S:g}; "
        "catching: until all throws are done)",
    )
    parser.add_argument(
        "--seeds",
        "--seed",
        dest="seeds",
        metavar="SEEDS",
        type=seed_list,
        default=[0],
        help="seed(s) of every episode: N, A-B or a list like 0,2,5; with several, each episode runs once per "
        "seed and each metric gets its mean and 95 %% interval over the seeds (default: 0)",
    )
    parser.add_argument("--out", metavar="DIR", default=DEFAULT_OUT, help=f"output folder (default: {DEFAULT_OUT})")
    parser.add_argument(
        "--workers", metavar="N", type=integer(1), help="episodes at a time, one process each (default: CPU count)"
    )
    parser.add_argument(
        "--weights",
        metavar="TASK=FILE",
        action="append",
        default=[],
        help="weights TOML merged over TASK's defaults (rolling: all axes); repeat for several tasks",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="plan in real time (the planner in a thread on the wall clock, as `dexmpc run --realtime`): "
        "episodes run one at a time on all cores; several --seeds give the spread that single real-time runs "
        "cannot",
    )
    parser.add_argument("--throws", metavar="N", type=integer(1), default=100, help="catching throws (default: 100)")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the episodes that the evaluation in --out finished (it must have planned the same episodes "
        "with the same settings, on this MuJoCo version) and run the others; results are saved after every "
        "episode, so a stopped or killed evaluation resumes where it was",
    )
    add_planner_arguments(
        parser,
        title="planner (default: each task's; see docs/planners.md)",
        planner_help="every episode's planner, ps, mppi or cem, at each task's K, T, knots, sigma and iterations "
        "(default: each task's); the parameter flags below set every episode's",
    )
    add_plant_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace, episode_fn=None) -> int:
    """The command; episode_fn: a stand-in for `run_episode` (see `run_episodes`)."""
    if args.realtime and (args.workers or 1) > 1:
        raise ConfigError("--realtime runs one episode at a time on all cores; leave out --workers")
    tasks = parse_tasks(args.tasks)
    weights = parse_weights(args.weights)
    planner = planner_overrides(args)
    plant = plant_options(args)
    plant["plant"].check_model_loads()  # before any worker starts
    specs = plan_seeded_episodes(
        tasks,
        args.seeds,
        duration=args.duration,
        weights=weights,
        throws=args.throws,
        plant_options=plant,
        planner=planner,
        realtime=args.realtime,
    )
    out = prepare_out(args.out)
    machine = machine_info(args.realtime)
    finished = finished_episodes(out, specs, machine["mujoco"]) if args.resume else ({}, {})
    left = len(specs) - len(finished[0])
    workers = 1 if args.realtime else max(1, min(args.workers or os.cpu_count() or 1, left))
    settings = {
        "tasks": tasks,
        "duration_s": args.duration,
        "duration_text": duration_text(args.duration, tasks, args.throws),
        "seed": args.seeds[0],
        **({"seeds": args.seeds} if len(args.seeds) > 1 else {}),
        "throws": args.throws,
        **({"realtime": True} if args.realtime else {}),
        "plant": {
            **plant["plant"].describe(),
            "feedback": plant["feedback"],
            "joint_feedback": plant["joint_feedback"],
            **({"ball_offset": plant["ball_offset"]} if plant["ball_offset"] is not None else {}),
            **({"hand_params": plant["hand_params"]} if "hand_params" in plant else {}),
        },
        "workers": workers,
        **({"planner": planner} if planner else {}),
        "weights": weights,
        "out": str(out),
        **({"resumed_episodes": sorted(finished[0])} if finished[0] else {}),
    }
    kept = f", {len(finished[0])} kept from the evaluation there" if finished[0] else ""
    print(
        f"{PROG}: eval: {len(specs)} episode(s) ({', '.join(s.name for s in specs)}), {workers} at a time, "
        f"{settings['duration_text']} -> {out}{kept}",
        file=sys.stderr,
        flush=True,
    )

    def checkpoint(outcome: EvalOutcome, name: str) -> None:
        """What has finished, on disk now: a killed evaluation keeps it, --resume reads it."""
        with interrupts_held(deliver_after=True):
            if name in outcome.series:
                save_series(out, name, outcome.series[name])
            write_records(out, outcome, settings, machine)

    start = EvalOutcome(list(specs), dict(finished[0]), dict(finished[1]))
    if not args.resume:
        clear_series(out)  # an earlier evaluation's plot data must not pass for this one's
    with interrupts_held(deliver_after=True):
        write_records(out, start, settings, machine)  # this evaluation's plan, before any episode

    def on_done(name: str, entry: dict, finished: int, total: int) -> None:
        if "error" in entry:
            what = f"FAILED: {entry['error']}"
        else:
            timing = entry.get("timing") or {}
            rtf = timing.get("realtime_factor")
            what = f"done in {timing.get('wall_time_s', 0.0):.1f} s" + (
                f" (real-time factor {rtf:.3g})" if rtf is not None else ""
            )
        print(f"{PROG}: [{finished}/{total}] {name} {what}", file=sys.stderr, flush=True)

    outcome = run_episodes(
        specs, workers=workers, on_done=on_done, episode_fn=episode_fn, finished=finished, checkpoint=checkpoint
    )
    with interrupts_held():  # a second Ctrl-C must not cut the result files short
        paths = write_outputs(out, outcome, settings, machine)
    if outcome.interrupted:
        done = len(outcome.results)
        print(
            f"{PROG}: interrupted: {done}/{len(specs)} episodes finished; their results are in {paths['results.json']}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    _print_summary(outcome, paths, Console())
    failed = outcome.failed()
    for name in failed:
        print(f"{PROG}: error: episode {name} failed: {outcome.results[name]['error']}", file=sys.stderr)
    return EXIT_FAILED if failed else 0


def _print_summary(outcome, paths: dict, console: Console) -> None:
    table = Table(title="dexmpc eval", header_style="bold")
    table.add_column("episode")
    table.add_column("result")
    table.add_column("real-time factor", justify="right")
    for spec in outcome.specs:
        entry = outcome.results.get(spec.name)
        rtf = ((entry or {}).get("timing") or {}).get("realtime_factor")
        table.add_row(spec.name, summary_cell(entry), f"{rtf:.3g}" if rtf is not None else "-")
    console.print(table)
    failed = outcome.failed()
    if failed:
        console.print(f"[red]{len(failed)} failed:[/red] {', '.join(failed)} (errors in {paths['results.json']})")
    console.print(f"results: {paths['results.md']}  {paths['results.json']}")
