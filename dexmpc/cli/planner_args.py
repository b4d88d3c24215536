"""The planner flags (`--planner` and each planner's parameters), one group for `run`, `eval`,
`search` and `adapt`, and the settings they give (docs/planners.md)."""

from __future__ import annotations

import argparse
from collections.abc import Mapping

from dexmpc.cli.argtypes import from_field, on_off
from dexmpc.cost.weights import ConfigError
from dexmpc.planners.registry import config_type, owners, parameter_field, planner_names

# flag (dest) -> planner config field (dexmpc.planners: the shared sampling ones, then each
# planner's own); each flag's type (limits) and help come from the field
PLANNER_FLAGS = {
    "order": "order",
    "knots": "num_knots",
    "samples": "num_samples",
    "horizon": "horizon",
    "sigma": "sigma",
    "plan_iterations": "iterations",
    "noise_correlation": "noise_correlation",
    "shared_actuators": "shared_noise_actuators",  # names, resolved against the model by run_task
    "temperature": "temperature",
    "ess_fraction": "ess_fraction",
    "elites": "num_elites",
    "std_min": "std_min",
    "smoothing": "smoothing",
    "library": "library",  # a path: its own flag, below
    "library_candidates": "library_candidates",
    "hold_sends": "hold_sends",
}
TEXT_FLAGS = ("shared_actuators", "library")  # actuator names and a path, not numbers: their own flags
SWITCH_FLAGS = ("hold_sends",)  # on / off
PLANNER_HELP = (
    "sampling planner: ps (Predictive Sampling), mppi or cem (default: the task's, ps); "
    "another than the task's keeps the task's K, T, knots, order, sigma and iterations"
)
_FLAG_DESTS = "_planner_flag_dests"  # the namespace entry: {planner flag: its dest on this command}


def add_planner_arguments(
    parser: argparse.ArgumentParser,
    *,
    title: str = "planner (default: the task's, Table I unless tuned; see docs/planners.md)",
    planner_help: str = PLANNER_HELP,
    renamed: Mapping[str, str] | None = None,
) -> None:
    """`--planner` and every planner parameter flag, in one argument group of `parser`.
    renamed: {flag dest: another dest} for a command where a flag's name is taken (adapt's
    --temperature is the proposer's; its planner flag is --planner-temperature)."""
    dests = {flag: (renamed or {}).get(flag, flag) for flag in PLANNER_FLAGS}
    group = parser.add_argument_group(title)
    group.add_argument("--planner", choices=planner_names(), help=planner_help)
    for flag, field_name in PLANNER_FLAGS.items():
        if flag in TEXT_FLAGS:  # added below
            continue
        field = parameter_field(field_name)
        kind = on_off if flag in SWITCH_FLAGS else from_field(field)
        metavar = "on|off" if flag in SWITCH_FLAGS else None
        group.add_argument(_flag(dests[flag]), dest=dests[flag], type=kind, metavar=metavar, help=field.description)
    group.add_argument(
        _flag(dests["shared_actuators"]),
        dest=dests["shared_actuators"],
        metavar="NAMES",
        help="actuators in the shared draw: all, or comma-separated names such as index_mcp,index_pip "
        "(default: the task's; flipping_arm shares the four fingers' only)",
    )
    group.add_argument(
        _flag(dests["library"]),
        dest=dests["library"],
        metavar="PATH",
        help="plan library (.npz from `dexmpc library build`) whose plans for the nearest states are "
        "the last --library-candidates candidates each iteration (default: the task's, none)",
    )
    parser.set_defaults(**{_FLAG_DESTS: dests})


def planner_overrides(args: argparse.Namespace) -> dict:
    """--planner and the planner flags given, as planner settings (`name` and config fields);
    ConfigError (one line) for a flag of another planner than --planner's (without --planner, the
    planner's own settings check, in run_task, names the parameter)."""
    dests: dict[str, str] = getattr(args, _FLAG_DESTS)
    given = {dests[flag]: field for flag, field in PLANNER_FLAGS.items() if getattr(args, dests[flag]) is not None}
    if args.planner is None:
        return {field: getattr(args, dest) for dest, field in given.items()}
    for dest, field in given.items():
        if field not in config_type(args.planner).model_fields:
            theirs = " and ".join(owners(field))
            raise ConfigError(f"{_flag(dest)} is a parameter of {theirs}, not of --planner {args.planner}")
    return {"name": args.planner, **{field: getattr(args, dest) for dest, field in given.items()}}


def _flag(dest: str) -> str:
    return f"--{dest.replace('_', '-')}"
