"""The `dexmpc` command.

    dexmpc run TASK [--axis -y] [--duration 120] [--seed 0] [--json out.json] [--video out.mp4]
                    [--viewer] [--realtime] [--model ours|official] [--model-path PATH] [--weights FILE]
                    [--throws 100] [--target-height M] [--planner ps|mppi|cem] [planner settings]
    dexmpc eval [--tasks rolling,flipping,flipping_arm,catching] [--duration 600] [--seed 0] [--out DIR]
                [--workers N] [--weights TASK=FILE ...] [--throws 100] [--planner ps|mppi|cem]
    dexmpc bench planner [--planner ps|mppi|cem] [--json out.json] [--ks 10,32,64] [--horizon 25] [--iterations 60]
    dexmpc calibrate LOG... --out params.toml [--holdout LOG...] [--window 0.25] [--trials 60] [--study FILE.db]
    dexmpc gui TASK [--axis -y] [--port 8080] [--host 127.0.0.1] [--seed 0] [--weights FILE]
    dexmpc bench tracker [--frames 10000] [--seed 0] [--occlusion 0.5] [--outliers 0.3] [--noise-mm 0.5]
                         [--max-speed 3] [--json out.json]

Exit codes: 0 ok; 1 a run that failed (the plant's simulation kept diverging, an eval episode
failed, the video could not be written); 2 bad input (one line ``dexmpc: error: ...`` on stderr,
before anything runs); 130 Ctrl-C and 143 SIGTERM, after writing the JSON of the part that ran
(when --json was given).
"""

from __future__ import annotations

import os

# MuJoCo picks its GL backend when first imported: headless EGL unless the user chose otherwise.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import signal
import sys
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from dexmpc.cli import (
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    EXIT_USAGE,
    PROG,
    adapt_cmd,
    calibrate_cmd,
    eval_cmd,
    gui_cmd,
    hand_cmd,
    library_cmd,
    search_cmd,
)
from dexmpc.cli.argtypes import (
    duration_seconds,
    fraction,
    from_field,
    integer,
    lookahead,
    named_angles,
    non_negative_seconds,
    number,
    point3_or_settled,
    seed,
)
from dexmpc.cli.planner_args import add_planner_arguments, planner_overrides
from dexmpc.cli.plant_args import add_plant_arguments, plant_options
from dexmpc.cli.robust_args import add_robust_arguments, robust_settings
from dexmpc.cost.weights import ConfigError
from dexmpc.models.official import ModelLoadError
from dexmpc.planners.registry import parameter_field, planner_names
from dexmpc.planners.rollout_backend import rollout_threads
from dexmpc.runtime.bench import bench_planner, machine_info
from dexmpc.runtime.bench_tracker import bench_tracker
from dexmpc.runtime.closed_loop import PlantDiverged
from dexmpc.runtime.episode import EpisodeInterrupted, run_task
from dexmpc.runtime.outputs import check_output_path, interrupts_held, write_json
from dexmpc.runtime.spec import RunSpec
from dexmpc.sensing.markers import MarkerNoise
from dexmpc.tasks.base import TaskError
from dexmpc.tasks.registry import REFERENCE_TASK, task_names
from dexmpc.tasks.registry import task_options as accepted_task_options
from dexmpc.text import one_line


class UsageError(Exception):
    """A command-line error; the message is one line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{message} (see '{self.prog} --help')")


# --- argument types -------------------------------------------------------------------------


def _ks(text: str) -> list[int]:
    parse = from_field(parameter_field("num_samples"))
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise argparse.ArgumentTypeError("give at least one K, e.g. 10,32,64")
    return [parse(p) for p in parts]


# flags whose values may start with "-" (an axis -y, a point -0.02,0,0)
DASHED_VALUE_FLAGS = ("--axis", "--in-hand-point")


def _join_dashed_values(argv: Sequence[str]) -> list[str]:
    """`--axis -y` -> `--axis=-y` (and --in-hand-point): argparse would take `-y` for an option and
    report a missing value."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        if token == "--":
            out.extend(argv[i:])
            break
        if token in DASHED_VALUE_FLAGS and i + 1 < len(argv) and not argv[i + 1].startswith("--"):
            out.append(f"{token}={argv[i + 1]}")
            i += 2
            continue
        out.append(token)
        i += 1
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Sampling-based MPC for in-hand manipulation on the Faive Hand P0.",
        allow_abbrev=False,
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run = commands.add_parser(
        "run",
        help="run a task in closed loop and report its metrics",
        description="Run a task in closed loop (lock-step by default) and print its metrics.",
        allow_abbrev=False,
    )
    run.add_argument("task", metavar="TASK", help=f"task name: {', '.join(task_names())}")
    run.add_argument("--axis", help="rolling only: axis in the hand frame, +x -x +y -y +z -z (default: the task's, -y)")
    run.add_argument(
        "--duration",
        type=duration_seconds,
        help="simulated seconds (default: 120; catching: until all throws are done)",
    )
    run.add_argument("--throws", metavar="N", type=integer(1), help="catching only: number of throws (default: 100)")
    run.add_argument(
        "--target-height",
        metavar="M",
        type=number(what="height in metres"),
        help="flipping tasks only: target flip height in metres above the palm (default: the task's)",
    )
    run.add_argument(
        "--in-hand-point",
        metavar="X,Y,Z|settled",
        type=point3_or_settled,
        help="In Hand's target in metres, hand frame, from the palm's optimal point, or 'settled': where the "
        "ball comes to rest on the planner's own hand held at its pose (default: the task's; flipping: -0.02,0,0)",
    )
    run.add_argument(
        "--hold-pose",
        metavar="NAME=RAD,...",
        type=named_angles,
        help="the hand's starting pose and Hold Ball's target, changed for the actuators named "
        "(e.g. thumb_cmc=0.6; default: the task's, docs/extending.md)",
    )
    run.add_argument("--seed", type=seed, default=0, help="random seed (default: 0)")
    run.add_argument("--json", metavar="PATH", help="write the result (metrics, config, timing) as JSON")
    run.add_argument("--video", metavar="PATH", help="record an MP4 of the side camera (30 fps)")
    run.add_argument("--viewer", action="store_true", help="show the run in the MuJoCo viewer (needs a display)")
    run.add_argument(
        "--realtime",
        action="store_true",
        help="planner on the wall clock instead of lock-step (the default with a twin --plant)",
    )
    run.add_argument(
        "--lookahead",
        type=lookahead,
        metavar="auto|S",
        help="real time: plan from the estimate predicted ahead by S seconds with the plan in flight, or "
        "auto (to the control period the plan will first act in), or 0 (off); default: the task's (flipping's: auto), "
        "else off",
    )
    run.add_argument(
        "--lockstep",
        action="store_true",
        help="the planner's iterations per control period of simulated time, reproducible "
        "(the default, except with a twin --plant)",
    )
    run.add_argument(
        "--model",
        choices=("ours", "official"),
        help="hand model (default: ours; official when --model-path is given)",
    )
    run.add_argument("--model-path", metavar="PATH", help="the official P0 MJCF (faive_hand.xml)")
    run.add_argument("--weights", metavar="FILE", help="weights TOML merged over the task's defaults")
    run.add_argument(
        "--log",
        metavar="FILE.npz",
        help="write the run log `dexmpc calibrate` reads: commands, observed ball, joint measurements",
    )
    run.add_argument("--nthread", type=integer(1), help="rollout threads (default: CPU count)")
    add_plant_arguments(run)
    add_planner_arguments(run)
    add_robust_arguments(run)
    run.set_defaults(func=_cmd_run)

    bench = commands.add_parser(
        "bench",
        help="benchmarks",
        description="Benchmarks.",
        allow_abbrev=False,
    )
    benches = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    planner = benches.add_parser(
        "planner",
        help="planner iteration vs. raw rollout time, and the largest K at 30 Hz",
        description=(
            "Time a planner's iterations and raw rollouts on the rolling scene for each K, "
            "find the largest K whose iteration fits 1/30 s, and the lock-step real-time factor."
        ),
        allow_abbrev=False,
    )
    planner.add_argument("--json", metavar="PATH", help="write the results as JSON")
    planner.add_argument(
        "--planner", choices=planner_names(), default="ps", help="the planner timed: ps, mppi or cem (default: ps)"
    )
    planner.add_argument("--ks", type=_ks, default=[10, 32, 64], help="candidate counts K (default: 10,32,64)")
    horizon = from_field(parameter_field("horizon"))
    planner.add_argument("--horizon", type=horizon, default=25, help="steps T (default: 25)")
    planner.add_argument("--iterations", type=integer(1), default=60, help="timed iterations per K (default: 60)")
    planner.add_argument("--nthread", type=integer(1), help="rollout threads (default: CPU count)")
    planner.add_argument(
        "--rtf-duration",
        type=non_negative_seconds,
        default=10.0,
        help="simulated seconds of the lock-step real-time-factor run; 0 skips it (default: 10)",
    )
    planner.add_argument(
        "--warmup",
        type=non_negative_seconds,
        default=2.0,
        help="closed-loop seconds before timing, for a realistic state (default: 2)",
    )
    add_robust_arguments(planner)
    planner.set_defaults(func=_cmd_bench_planner)
    tracker = benches.add_parser(
        "tracker",
        help="motion-capture ball tracker: centre error, no-fit fraction, time per frame",
        description=(
            "Track a ball moving through a workspace from synthetic marker frames (28 markers, noise, "
            "occlusion, ghost points) with the RANSAC sphere fit and Kalman filter; report the centre error."
        ),
        allow_abbrev=False,
    )
    tracker.add_argument(
        "--frames", type=integer(1, 10_000_000), default=10_000, help="frames at 100 Hz (default: 10000)"
    )
    tracker.add_argument("--seed", type=seed, default=0, help="random seed (default: 0)")
    tracker.add_argument(
        "--occlusion",
        type=fraction(what="occluded fraction"),
        default=0.5,
        help="share of the markers hidden by the palm, in [0, 1) (default: 0.5)",
    )
    tracker.add_argument(
        "--outliers",
        type=fraction(what="outlier fraction"),
        default=0.3,
        help="share of the returned points that are ghosts, in [0, 1) (default: 0.3)",
    )
    tracker.add_argument(
        "--noise-mm",
        type=number(allow_zero=True, what="noise in mm", high=50.0),
        default=0.5,
        help="per-marker position noise std in mm (default: 0.5)",
    )
    tracker.add_argument(
        "--max-speed",
        type=number(allow_zero=True, what="speed in m/s", high=100.0),
        default=3.0,
        help="largest ball speed in m/s (default: 3)",
    )
    tracker.add_argument("--json", metavar="PATH", help="write the results as JSON")
    tracker.set_defaults(func=_cmd_bench_tracker)
    gui = benches.add_parser(
        "gui",
        help="the browser GUI: the planner's rate kept, the page's update rate, a weight's latency",
        description=(
            "Run the task in real time without the GUI, then with it and a websocket client (a browser's "
            "part, in its own process) that types a weight every 0.5 s: the planner's iterations per second "
            "kept, the 3D view's update rate and how soon each typed weight is used by the planner."
        ),
        allow_abbrev=False,
    )
    gui.add_argument(
        "--task", choices=task_names(), default=REFERENCE_TASK[0], help=f"the task (default: {REFERENCE_TASK[0]})"
    )
    gui.add_argument("--duration", type=duration_seconds, default=20.0, help="seconds of each run (default: 20)")
    gui.add_argument("--nthread", type=integer(1), help="rollout threads (default: CPU count)")
    gui.add_argument("--json", metavar="PATH", help="write the results as JSON")
    gui.set_defaults(func=_cmd_bench_gui)
    search_cmd.add_parser(commands)
    adapt_cmd.add_parser(commands)
    eval_cmd.add_parser(commands)
    calibrate_cmd.add_parser(commands)
    hand_cmd.add_parser(commands)
    gui_cmd.add_parser(commands)
    library_cmd.add_parser(commands)
    return parser


# --- output ---------------------------------------------------------------------------------


def _error(message: object) -> None:
    print(f"{PROG}: error: {one_line(message)}", file=sys.stderr)


@contextmanager
def _one_line_warnings() -> Iterator[None]:
    """Warnings (video or viewer disabled) as `dexmpc: warning: ...`, one line each."""
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"{PROG}: warning: {one_line(message)}", file=sys.stderr)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


def _fmt(value: object) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e5 else f"{value:.3e}"
    return str(value)


def _metric_table() -> Table:
    """An empty two-column (metric, value) table, as run and bench tracker print them."""
    table = Table(show_header=True, header_style="bold")
    table.add_column("metric")
    table.add_column("value", justify="right")
    return table


def _print_run(result: dict, console: Console) -> None:
    cfg = result["config"]
    options = "  ".join(f"{k}={v}" for k, v in cfg["task_options"].items())
    console.print(
        f"[bold]{result['task']}[/bold]  {options}  hand={cfg['scene']['hand']}  mode={cfg['mode']}  "
        f"seed={cfg['seed']}  duration={cfg['duration_s']:g} s",
        highlight=False,
    )
    table = _metric_table()
    for name, value in result["metrics"].items():
        table.add_row(name, _fmt(value))
    table.add_section()
    for name, value in result["timing"].items():
        table.add_row(name, _fmt(value))
    console.print(table)


def _print_bench(result: dict, console: Console) -> None:
    machine = result["machine"]
    info = Table(title="machine", show_header=False)
    info.add_column("key")
    info.add_column("value")
    for key, value in machine.items():
        info.add_row(key, _fmt(value))
    console.print(info)

    rows = Table(title=f"planner iteration vs. raw rollout (T = {result['settings']['horizon']})", header_style="bold")
    for name in ("K", "R", "iterations", "plan ms", "rollout ms", "overhead ratio", "fits 30 Hz"):
        rows.add_column(name, justify="right")
    for row in result["planner"]:
        rows.add_row(
            str(row["k"]),
            str(row["variants"]),
            str(row["iterations"]),
            _fmt(row["median_plan_ms"]),
            _fmt(row["median_rollout_ms"]),
            _fmt(row["overhead_ratio"]),
            "yes" if row["fits_30hz"] else "no",
        )
    console.print(rows)
    search = result["max_k_search"]
    note = " (capped: K_MAX fits)" if search["capped_at_k_max"] else ""
    if search["resolution"] > 1:
        note += f" (resolution {search['resolution']})"
    console.print(f"max K at 30 Hz: [bold]{result['max_k_at_30hz']}[/bold]{note}")
    lockstep = result.get("lockstep")
    if lockstep:
        console.print(
            f"lock-step rolling, {lockstep['duration_s']:g} s: real-time factor "
            f"[bold]{_fmt(lockstep['realtime_factor'])}[/bold], median plan {_fmt(lockstep['median_plan_ms'])} ms"
        )


@contextmanager
def _status(console: Console, message: str) -> Iterator:
    """A transient spinner on a terminal (yields its update function); nothing otherwise."""
    if not console.is_terminal:
        yield lambda _message: None
        return
    with console.status(message) as status:
        yield lambda text: status.update(text)


# --- commands -------------------------------------------------------------------------------


RUN_TASK_FLAGS = {
    "axis": "--axis",
    "throws": "--throws",
    "target_height": "--target-height",
    "in_hand_point": "--in-hand-point",
    "hold_pose": "--hold-pose",
}


def _run_task_options(args: argparse.Namespace) -> dict:
    """--throws, --target-height, --in-hand-point and --hold-pose as task options; TaskError (one
    line) for a flag the task does not take (--axis included, which run_task passes itself)."""
    accepted = accepted_task_options(args.task)  # TaskError for an unknown task
    for option, flag in RUN_TASK_FLAGS.items():
        if getattr(args, option) is not None and option not in accepted:
            users = [name for name in task_names() if option in accepted_task_options(name)]
            raise TaskError(f"{flag} applies only to {' and '.join(users) or 'no task'} (not {args.task!r})")
    return {o: getattr(args, o) for o in RUN_TASK_FLAGS if o != "axis" and getattr(args, o) is not None}


def _cmd_run(args: argparse.Namespace) -> int:
    model = args.model or ("official" if args.model_path else "ours")
    options = _run_task_options(args)
    check_output_path(args.json, "JSON")
    if args.realtime and args.lockstep:
        raise ConfigError("--realtime and --lockstep exclude each other")
    plant = plant_options(args)
    realtime = args.realtime or (plant["plant"].is_twin and not args.lockstep)  # a twin runs as the robot does
    spec = RunSpec(
        args.task,
        axis=args.axis,
        duration=args.duration,
        seed=args.seed,
        model=model,
        model_path=args.model_path,
        weights_path=args.weights,
        task_options=options,
        planner={**planner_overrides(args), **robust_settings(args)},
        realtime=realtime,
        nthread=args.nthread,
        viewer=args.viewer,
        **plant,
        video_path=args.video,
        log_path=args.log,
        lookahead=args.lookahead,
    )
    stderr = Console(stderr=True)
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.1f}/{task.total:g} s simulated"),
        TimeElapsedColumn(),
        console=stderr,
        transient=True,
        disable=not stderr.is_terminal,  # a redirected stderr gets no bar, not even a blank line
    )
    interrupted = False
    with progress:
        bar = progress.add_task(args.task, total=args.duration or 0.0)  # catching: its max_duration, below
        try:
            result, _log = run_task(spec, on_progress=lambda t, total: progress.update(bar, completed=t, total=total))
        except EpisodeInterrupted as stop:
            result, interrupted = stop.result, True
    if interrupted:
        if args.json:
            with interrupts_held():
                write_json(args.json, result)
        where = f"; partial result in {args.json}" if args.json else ""
        print(f"{PROG}: interrupted at {result['simulated_s']:.2f} s simulated{where}", file=sys.stderr)
        return EXIT_INTERRUPTED
    _print_run(result, Console())
    if args.json:
        with interrupts_held():
            write_json(args.json, result)
    if result.get("video"):
        print(f"video: {result['video']}")
    if args.log:
        print(f"log: {args.log}")
    if result.get("video_error"):  # the result above is complete; only the video is missing
        _error(result["video_error"])
        return EXIT_FAILED
    return 0


def _cmd_bench_planner(args: argparse.Namespace) -> int:
    check_output_path(args.json, "JSON")
    with _status(Console(stderr=True), "benchmarking") as status:
        result = bench_planner(
            ks=args.ks,
            horizon=args.horizon,
            iterations=args.iterations,
            nthread=args.nthread,
            rtf_duration=args.rtf_duration,
            warmup_s=args.warmup,
            planner=args.planner,
            robust=robust_settings(args),
            on_progress=status,
        )
    _print_bench(result, Console())
    if args.json:
        write_json(args.json, result)
    return 0


def _cmd_bench_gui(args: argparse.Namespace) -> int:
    check_output_path(args.json, "JSON")
    try:
        from dexmpc.gui.bench import bench_gui
    except ImportError as exc:  # viser missing: the gui extra
        raise ConfigError(f"the GUI needs viser: pip install 'dexmpc[gui]' ({exc})") from None
    options = REFERENCE_TASK[1] if args.task == REFERENCE_TASK[0] else {}
    with _status(Console(stderr=True), "benchmarking the GUI") as status:
        result = {"machine": machine_info(rollout_threads(args.nthread)),
                  **bench_gui(args.task, args.duration, args.nthread, options, on_progress=status)}  # fmt: skip
    table = Table(title=f"GUI, {args.task} in real time, {args.duration:g} s", show_header=False)
    table.add_column("measure")
    table.add_column("value", justify="right")
    for key, value in result.items():
        if key != "machine":
            table.add_row(key, _fmt(value))
    Console().print(table)
    if args.json:
        write_json(args.json, result)
    return 0


def _print_bench_tracker(result: dict, console: Console) -> None:
    settings, noise = result["settings"], result["settings"]["noise"]
    console.print(
        f"tracker: {settings['frames']} frames at {settings['rate_hz']:g} Hz, seed {settings['seed']}, "
        f"occlusion {noise.occluded_fraction:g}, outliers {noise.outlier_fraction:g}, "
        f"noise {noise.noise_std_m * 1e3:g} mm, speeds up to {settings['max_speed_mps']:g} m/s",
        highlight=False,
    )
    table = _metric_table()
    for name in (
        "error_mm_mean",
        "error_mm_std",
        "error_mm_median",
        "error_mm_p99",
        "error_mm_max",
        "no_fit_fraction",
        "filtered_error_mm_mean",
        "filtered_error_mm_p99",
        "filtered_error_mm_max",
        "held_back_fraction",
        "velocity_error_mps_median",
        "points_per_frame_mean",
        "time_per_frame_ms",
        "time_per_frame_ms_p99",
    ):
        table.add_row(name, _fmt(result[name]))
    console.print(table)
    target = result["target"]
    verdict = "meets" if result["meets_target"] else "misses"
    console.print(
        f"{verdict} the target: mean < {target['error_mm_mean_below']:g} mm, std < {target['error_mm_std_below']:g} mm"
    )


def _cmd_bench_tracker(args: argparse.Namespace) -> int:
    check_output_path(args.json, "JSON")
    noise = MarkerNoise(
        noise_std_m=args.noise_mm / 1e3, occluded_fraction=args.occlusion, outlier_fraction=args.outliers
    )
    with _status(Console(stderr=True), "benchmarking") as status:
        result = bench_tracker(
            frames=args.frames, seed=args.seed, noise=noise, max_speed=args.max_speed, on_progress=status
        )
    _print_bench_tracker(result, Console())
    if args.json:
        write_json(args.json, result)
    return 0


@contextmanager
def _sigterm_as_interrupt() -> Iterator[list[bool]]:
    """SIGTERM raises KeyboardInterrupt in the main thread, so a `kill` stops a run as Ctrl-C does
    (partial results written); yields a flag list, [True] once SIGTERM came."""
    terminated: list[bool] = []

    def terminate(_signum: int, _frame: object) -> None:
        terminated.append(True)
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, terminate)
    except ValueError:  # not the main thread: leave signals alone
        yield terminated
        return
    try:
        yield terminated
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `dexmpc`; returns the exit status (0 ok, 1 a failed run, 2 bad input,
    130 on Ctrl-C, 143 on SIGTERM)."""
    argv = _join_dashed_values(sys.argv[1:] if argv is None else list(argv))
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        _error(exc)
        return EXIT_USAGE
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    with _sigterm_as_interrupt() as terminated:
        status = _dispatch(args)
    return EXIT_TERMINATED if terminated and status == EXIT_INTERRUPTED else status


def _dispatch(args: argparse.Namespace) -> int:
    try:
        with _one_line_warnings():
            return args.func(args)
    except (ConfigError, TaskError, ModelLoadError) as exc:
        _error(exc)
        return EXIT_USAGE
    except PlantDiverged as exc:
        _error(exc)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
