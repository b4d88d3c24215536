"""`dexmpc gui`: watch a task's closed loop in real time in a browser and steer its weights.

    dexmpc gui TASK [--axis -y] [--port 8080] [--host 127.0.0.1] [--seed 0] [--weights FILE]

Runs until Ctrl-C (exit 130) or until the loop fails (exit 1).
"""

from __future__ import annotations

import argparse
import sys

from dexmpc.cli import EXIT_FAILED, EXIT_INTERRUPTED, PROG
from dexmpc.cli.argtypes import integer, lookahead, seed
from dexmpc.cli.planner_args import add_planner_arguments, planner_overrides
from dexmpc.cli.plant_args import add_plant_arguments, plant_options
from dexmpc.cost.weights import ConfigError
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.registry import task_names
from dexmpc.text import one_line


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    gui = subparsers.add_parser(
        "gui",
        help="watch a task live in a browser (viser) and move its cost weights",
        description=(
            "Run a task's closed loop in real time, served as a web page (viser): the hand and the ball "
            "in 3D, a slider for every cost weight and for sigma, each cost term's value, the planner's "
            "iterations per second and the task's metrics so far; 'Save weights' writes a --weights file."
        ),
        allow_abbrev=False,
    )
    gui.add_argument("task", metavar="TASK", help=f"task name: {', '.join(task_names())}")
    gui.add_argument("--axis", help="rolling only: axis in the hand frame, +x -x +y -y +z -z (default: -y)")
    gui.add_argument("--port", type=integer(1, 65535), default=8080, help="the page's port (default: 8080)")
    gui.add_argument("--host", default="127.0.0.1", help="address to serve on (default: 127.0.0.1, this machine only)")
    gui.add_argument("--seed", type=seed, default=0, help="random seed (default: 0)")
    gui.add_argument("--weights", metavar="FILE", help="weights TOML merged over the task's defaults")
    gui.add_argument("--nthread", type=integer(1), help="rollout threads (default: CPU count)")
    gui.add_argument(
        "--lookahead", type=lookahead, metavar="auto|S",
        help="plan from the estimate predicted ahead by S seconds with the plan in flight, auto, or 0 (off); "
        "default: the task's (flipping's: auto)",
    )  # fmt: skip
    add_plant_arguments(gui)
    add_planner_arguments(gui)
    gui.set_defaults(func=run)
    return gui


def run(args: argparse.Namespace) -> int:
    try:
        from dexmpc.gui.app import GuiSession
    except ImportError as exc:  # viser missing: the gui extra
        raise ConfigError(f"the GUI needs viser: pip install 'dexmpc[gui]' ({exc})") from None
    spec = RunSpec(args.task, axis=args.axis, seed=args.seed, weights_path=args.weights, realtime=True,
                   nthread=args.nthread, lookahead=args.lookahead, planner=planner_overrides(args),
                   **plant_options(args))  # fmt: skip
    session = GuiSession(spec, host=args.host, port=args.port).start()
    print(f"{PROG}: serving {args.task} on {session.url} (Ctrl-C to stop)", file=sys.stderr)
    try:
        while not session.wait(0.5):
            pass
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    finally:
        session.close()
    if session.error is not None:
        print(f"{PROG}: error: {one_line(session.error)}", file=sys.stderr)
        return EXIT_FAILED
    return 0
