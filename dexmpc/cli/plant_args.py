"""The plant and sensing flags `run`, `eval`, `search` and `gui` share: which hand the controller
acts on, what it measures (issue 17) and the calibrated model it plans on (issue 19)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from dexmpc.cli.argtypes import interval
from dexmpc.cost.weights import ConfigError
from dexmpc.estimation import FEEDBACK_MODES, JOINT_FEEDBACK
from dexmpc.estimation.offset import check_offset
from dexmpc.plants.twin import PERTURBATIONS, PLANT_NAMES, PlantSpec
from dexmpc.sensing.markers import MarkerNoise
from dexmpc.text import one_line

_FRACTION = {"ge": 0.0, "lt": 1.0}
# flag -> (MarkerNoise field, scale from the flag's unit to the field's, the flag's limits, help)
MARKER_FLAGS = {
    "marker_noise_mm": ("noise_std_m", 1e-3, {"ge": 0.0, "le": 50.0}, "per-marker position noise std, mm"),
    "occlusion": ("occluded_fraction", 1.0, _FRACTION, "share of the markers hidden by the palm"),
    "outliers": ("outlier_fraction", 1.0, _FRACTION, "share of the points that are ghosts"),
    "dropout": ("dropout_probability", 1.0, _FRACTION, "probability a visible marker is lost in a frame"),
    "latency_ms": ("latency_s", 1e-3, {"ge": 0.0, "le": 1000.0}, "motion-capture latency, ms"),
}


def add_plant_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "plant and sensing (default: the planner's own model with its full state; see docs/plants.md)"
    )
    group.add_argument(
        "--plant",
        choices=PLANT_NAMES,
        default="sim",
        help="the hand acted on: sim (the planner's model), official (the authors' MJCF as the physical "
        "hand, with --plant-model-path) or perturbed (ours with --perturb factors)",
    )
    group.add_argument("--plant-model-path", metavar="PATH", help="the authors' faive_hand.xml, for --plant official")
    group.add_argument(
        "--perturb",
        metavar="NAME=F,...",
        help=f"--plant perturbed: factors on our model's physics, from {', '.join(PERTURBATIONS)} "
        "(e.g. friction=0.7,ball_mass=1.2,kp=0.8)",
    )
    group.add_argument(
        "--feedback",
        choices=FEEDBACK_MODES,
        default="full",
        help="what the planner gets: full (the plant's whole state) or markers (the paper's sensing: the "
        "ball's position from motion-capture markers injected into the planner's own simulation)",
    )
    group.add_argument(
        "--joint-feedback",
        choices=tuple(JOINT_FEEDBACK),
        default="none",
        help="with --feedback markers: none (joints from the planner's simulation alone, as on the paper's "
        "hand), true (the plant's joint angles, for diagnosis) or ekf (estimated from the plant's tendon "
        "lengths, as a tendon-driven hand's motor encoders give them: dexmpc/hardware/ekf.py)",
    )
    group.add_argument(
        "--ball-offset",
        metavar="X,Y,Z|measure",
        type=ball_offset,
        help="with --feedback markers: added to every tracked ball position, mm in the palm frame (+x toward "
        "the fingertips, +z out of the palm), where the plant's palm holds the ball elsewhere than the "
        "planner's model; 'measure': measured on the plant first, with the ball placed on its palm "
        "(docs/plants.md; default: none)",
    )
    add_marker_arguments(group, when="with --feedback markers: ")
    add_hand_params_argument(group)


def add_hand_params_argument(group: argparse._ActionsGroup | argparse.ArgumentParser) -> None:
    group.add_argument(
        "--hand-params",
        metavar="FILE",
        help="plan on our model with these parameters (a TOML as `dexmpc calibrate --out` writes; "
        "see docs/calibration.md)",
    )


def ball_offset(text: str) -> tuple[float, float, float] | str:
    """--ball-offset: 'measure', or X,Y,Z in mm -> metres (argparse's one-line error otherwise)."""
    if text.strip() == "measure":
        return "measure"
    parts = text.split(",")
    try:
        values = check_offset(np.array([float(p) for p in parts]) / 1000.0)
    except ValueError as exc:
        message = str(exc) if len(parts) == 3 else "expected X,Y,Z in mm or 'measure'"
        raise argparse.ArgumentTypeError(f"{message} (got {text!r})") from None
    return (float(values[0]), float(values[1]), float(values[2]))


def add_marker_arguments(group: argparse._ActionsGroup, when: str = "") -> None:
    """The motion-capture noise flags (MARKER_FLAGS), each with its default; `when` starts each help."""
    defaults = MarkerNoise()
    for flag, (name, scale, limits, text) in MARKER_FLAGS.items():
        group.add_argument(
            f"--{flag.replace('_', '-')}",
            type=interval(**limits, what=flag.replace("_", " ")),
            metavar="X",
            help=f"{when}{text} (default: {getattr(defaults, name) / scale:g})",
        )


def marker_values(args: argparse.Namespace) -> dict[str, float]:
    """The MarkerNoise fields the marker flags set (in the fields' units), only those given."""
    return {
        name: getattr(args, flag) * scale
        for flag, (name, scale, _limits, _text) in MARKER_FLAGS.items()
        if getattr(args, flag, None) is not None
    }


def plant_options(args: argparse.Namespace) -> dict[str, Any]:
    """RunSpec keyword arguments (plant, feedback, joint_feedback, ball_offset, hand_params) from
    the flags; ConfigError (one line) for flags that do not go together."""
    marker_values_given = marker_values(args)
    if marker_values_given and args.feedback != "markers":
        flags = ", ".join(f"--{f.replace('_', '-')}" for f in MARKER_FLAGS if getattr(args, f, None) is not None)
        raise ConfigError(f"{flags}: only used with --feedback markers")
    try:
        markers = MarkerNoise(**marker_values_given) if args.feedback == "markers" else None
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        raise ConfigError(f"bad marker setting: {one_line(exc)}") from None
    spec = PlantSpec(
        args.plant,
        model_path=args.plant_model_path,
        perturb=args.perturb or {},
        markers=markers,
    )
    if args.ball_offset is not None and args.feedback != "markers":
        raise ConfigError("--ball-offset: only used with --feedback markers")
    return {
        "plant": spec,
        "feedback": args.feedback,
        "joint_feedback": JOINT_FEEDBACK[args.joint_feedback],
        "ball_offset": args.ball_offset,
        # only when given (an evaluation saved before the flag existed still resumes); absolute,
        # so its workers, and a resumed evaluation elsewhere, name the same file
        **({"hand_params": str(Path(args.hand_params).expanduser().resolve())} if args.hand_params else {}),
    }
