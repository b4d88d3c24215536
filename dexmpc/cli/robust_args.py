"""The randomized-rollout flags (`--variants`, `--vary`, `--risk` ...), shared by `run` and `bench planner`."""

from __future__ import annotations

import argparse

from dexmpc.cli.argtypes import from_field
from dexmpc.models.variations import PARAMETERS
from dexmpc.planners.registry import parameter_field
from dexmpc.planners.risk import RISK_MEASURES

# flag -> the planner config field it sets (every planner has them)
ROBUST_FLAGS = {
    "variants": "variants",
    "vary": "vary",
    "risk": "risk",
    "risk_alpha": "risk_alpha",
    "risk_aversion": "risk_aversion",
    "redraw_variants": "redraw_variants",
}


def add_robust_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("randomized rollouts (default: off; see docs/robust.md)")
    for flag in ("variants", "risk_alpha", "risk_aversion"):
        field = parameter_field(ROBUST_FLAGS[flag])
        group.add_argument(f"--{flag.replace('_', '-')}", type=from_field(field), help=field.description)
    group.add_argument(
        "--vary",
        metavar="RANGES",
        help="parameter ranges the model variants are drawn from, e.g. friction=0.6:1.4,palm_tilt_deg=0:30,"
        f"delay_steps=0:2 (parameters: {', '.join(PARAMETERS)})",
    )
    group.add_argument(
        "--risk", choices=RISK_MEASURES, help="how a candidate's costs on the variants combine (default: mean)"
    )
    group.add_argument(
        "--redraw-variants",
        action="store_const",
        const=True,
        help="new variants every planner iteration (default: drawn once)",
    )


def robust_settings(args: argparse.Namespace) -> dict:
    """The randomized-rollout flags given, as planner settings (checked by the planner config)."""
    return {field: getattr(args, flag) for flag, field in ROBUST_FLAGS.items() if getattr(args, flag) is not None}
