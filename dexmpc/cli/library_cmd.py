"""`dexmpc library build`: record a plan library (docs/planners.md, "Plan libraries").

    dexmpc library build TASK --out FILE.npz [--seeds 5-6] [--duration 180] [--workers 2]
                         [--axis AXIS] [planner flags]
"""

from __future__ import annotations

import argparse
import json

from dexmpc.cli import PROG
from dexmpc.cli.argtypes import duration_seconds, integer, seed_list
from dexmpc.cli.planner_args import add_planner_arguments, planner_overrides
from dexmpc.cost.weights import ConfigError
from dexmpc.runtime.library_build import build_library
from dexmpc.runtime.outputs import check_output_path
from dexmpc.runtime.spec import RunSpec


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    library = subparsers.add_parser(
        "library",
        help="plan libraries: the plans of full-budget lock-step runs, to seed a planner (--library)",
        allow_abbrev=False,
    )
    commands = library.add_subparsers(dest="library_command", metavar="COMMAND", required=True)
    build = commands.add_parser(
        "build",
        help="record a plan library from lock-step runs of a task",
        description=(
            "Run TASK in lock-step once per seed (its defaults and the planner flags given) and keep, for "
            "every control period, the state planned from and the plan the planner sent; write them as a "
            "plan library for `dexmpc run --library FILE --library-candidates N`. Record on other seeds "
            "than the ones you report."
        ),
        allow_abbrev=False,
    )
    build.add_argument("task", metavar="TASK", help="task name: catching, flipping, flipping_arm, rolling")
    build.add_argument("--out", metavar="FILE.npz", required=True, help="the library to write")
    build.add_argument("--seeds", type=seed_list, default=[5, 6], help="seeds to record: 5 | 5-6 | 5,7 (default: 5-6)")
    build.add_argument(
        "--duration", type=duration_seconds, default=180.0, help="simulated seconds per seed (default: 180)"
    )
    build.add_argument(
        "--workers", type=integer(1), default=1, help="seeds recorded at once, one process each (default: 1)"
    )
    build.add_argument("--nthread", type=integer(1), default=1, help="rollout threads per worker (default: 1)")
    build.add_argument("--axis", help="rolling only: axis in the hand frame (default: the task's)")
    add_planner_arguments(build)
    build.set_defaults(func=run)
    return library


def run(args: argparse.Namespace) -> int:
    check_output_path(args.out, "library", (".npz",))
    planner = planner_overrides(args)
    if planner.get("library_candidates") or planner.get("library"):
        raise ConfigError("a plan library is recorded without one (no --library, no --library-candidates)")
    spec = RunSpec(args.task, axis=args.axis, duration=args.duration, nthread=args.nthread, planner=planner)
    print(f"{PROG}: recording {args.task} on seeds {args.seeds}, {args.duration:g} s each, lock-step", flush=True)
    summary = build_library(spec, args.seeds, args.out, workers=args.workers)
    print(json.dumps(summary, indent=2, default=float))
    return 0
