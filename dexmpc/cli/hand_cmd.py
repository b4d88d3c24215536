"""`dexmpc hand`: the bridge to a physical hand (docs/hardware.md).

    dexmpc hand check --qtm HOST[:PORT] [--driver dynamixel --serial-port DEV | --driver udp --udp HOST:PORT]
    dexmpc hand run TASK --qtm HOST[:PORT] [driver flags] [--dry-run] [--duration S] [--log FILE.npz]
    dexmpc hand rehearse TASK --duration S [--plant sim|official|perturbed ...]

`check` moves nothing; `run` is the real-time loop on the hand; `rehearse` runs the whole bridge
against a simulated hand behind a fake QTM server and a fake Dynamixel bus.
"""

from __future__ import annotations

import argparse
import sys
from datetime import UTC, datetime
from pathlib import Path

from rich.console import Console
from rich.table import Table

from dexmpc.cli import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_USAGE, PROG
from dexmpc.cli.argtypes import duration_seconds, integer, interval, lookahead, seed
from dexmpc.cli.plant_args import add_hand_params_argument, add_marker_arguments, ball_offset, marker_values
from dexmpc.cost.weights import ConfigError
from dexmpc.hardware.errors import HardwareError, HardwareFailure
from dexmpc.hardware.session import (
    DEFAULT_MAX_JOINT_SPEED,
    DEFAULT_MOCAP_RATE_HZ,
    SAFE_POSES,
    BridgeOptions,
    check_hand_task,
)
from dexmpc.hardware.watchdog import WatchdogConfig
from dexmpc.runtime.outputs import check_output_path, interrupts_held, write_json
from dexmpc.text import one_line

DRIVER_NAMES = ("dynamixel", "udp")
DEFAULT_LOOKAHEAD = "auto"  # chosen on seeds 1 and 2 (docs/plants.md)
DEFAULT_LOG_DIR = "runs/hand"  # `hand run` without --log writes its log here


def _address(default_port: int | None) -> object:
    """HOST[:PORT] (default_port: None: the port must be given)."""

    def parse(text: str) -> tuple[str, int]:
        from dexmpc.hardware.mocap import parse_address

        try:
            host, port = parse_address(text, default_port or 0)  # 0: none given (never a valid port)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        if port == 0:
            raise argparse.ArgumentTypeError(f"bad address {text!r}: give HOST:PORT")
        return host, port

    return parse


def _ids(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"motor ids must be comma-separated integers (got {text!r})") from None
    if len(set(ids)) != len(ids) or not all(0 <= i <= 252 for i in ids):
        raise argparse.ArgumentTypeError(f"motor ids must be distinct, in 0..252 (got {text!r})")
    return ids


def _pose(text: str) -> str | tuple[float, ...]:
    if text in SAFE_POSES:
        return text
    try:
        return tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a safe pose is {' or '.join(SAFE_POSES)} or comma-separated joint angles (got {text!r})"
        ) from None


def _rate(text: str) -> float | None:
    if text == "all":
        return None
    return interval(gt=0.0, le=10_000.0, what="motion-capture rate")(text)


def _add_driver_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("driver (joint targets out)")
    group.add_argument("--driver", choices=DRIVER_NAMES, default="dynamixel", help="default: dynamixel")
    group.add_argument("--serial-port", metavar="DEV", help="--driver dynamixel: the U2D2's device, e.g. /dev/ttyUSB0")
    group.add_argument("--baudrate", type=integer(9600, 10_500_000), help="--driver dynamixel (default: 57600)")
    group.add_argument("--motor-ids", type=_ids, metavar="ID,...", help="--driver dynamixel: 11 ids (default: 1..11)")
    group.add_argument("--udp", type=_address(None), metavar="HOST:PORT", help="--driver udp: the lab's controller")
    group.add_argument("--tendon-model", metavar="FILE", help="tendon-model TOML (default: the shipped one)")


def given_ball_offset(text: str) -> tuple[float, float, float]:
    """--ball-offset on a hand: X,Y,Z in mm ('measure' needs a simulated plant)."""
    if text.strip() == "measure":
        raise argparse.ArgumentTypeError("on a hand, measure the offset with the ball on its palm and give X,Y,Z in mm")
    offset = ball_offset(text)
    assert not isinstance(offset, str)
    return offset


def _add_loop_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", metavar="TASK", help="a task without a simulated scenario (not catching's throws)")
    parser.add_argument("--axis", help="rolling: axis in the hand frame (default: -y)")
    parser.add_argument("--duration", type=duration_seconds, default=60.0, help="seconds (default: 60)")
    parser.add_argument("--seed", type=seed, default=0, help="planner seed (default: 0)")
    parser.add_argument("--weights", metavar="FILE", help="weights TOML merged over the task's defaults")
    add_hand_params_argument(parser)
    parser.add_argument("--json", metavar="PATH", help="write the result as JSON")
    parser.add_argument(
        "--log",
        metavar="FILE.npz",
        help="the run log `dexmpc calibrate` reads (hand run: default runs/hand/TASK-UTCTIME.npz)",
    )
    parser.add_argument("--nthread", type=integer(1), help="rollout threads (default: CPU count)")
    parser.add_argument(
        "--joint-feedback",
        choices=("none", "ekf"),
        default="none",
        help="none (joints from the planner's simulation alone, the paper's) or ekf (joint angles estimated "
        "from the motors' positions through the tendon model; Dynamixel only)",
    )
    parser.add_argument(
        "--lookahead",
        type=lookahead,
        default=DEFAULT_LOOKAHEAD,
        metavar="auto|S",
        help="plan from the estimate predicted ahead by S seconds with the plan in flight, or auto (to the "
        f"control period the plan will first act in), or 0 (default: {DEFAULT_LOOKAHEAD})",
    )
    parser.add_argument(
        "--ball-offset",
        type=given_ball_offset,
        metavar="X,Y,Z",
        help="mm added to every tracked ball position, in the palm frame: where your hand's palm holds the "
        "ball elsewhere than the model's (measure it with the ball on the palm; docs/plants.md)",
    )
    parser.add_argument(
        "--mocap-rate",
        type=_rate,
        default=DEFAULT_MOCAP_RATE_HZ,
        metavar="HZ",
        help=f"frames per second asked of QTM, or 'all' (default: {DEFAULT_MOCAP_RATE_HZ:g})",
    )
    guard = parser.add_argument_group("safety")
    guard.add_argument("--safe-pose", type=_pose, default="open", help="open (default), initial, or 11 angles")
    guard.add_argument(
        "--max-joint-speed",
        type=interval(gt=0.0, le=1000.0, what="joint speed"),
        default=DEFAULT_MAX_JOINT_SPEED,
        help=f"rad/s, every target rate-limited (default: {DEFAULT_MAX_JOINT_SPEED:g})",
    )
    limits = interval(gt=0.0, le=10_000.0, what="watchdog limit in ms")
    for name, text in (("frame", "marker frame"), ("fit", "tracker fit"), ("plan", "new plan")):
        guard.add_argument(
            f"--max-{name}-age-ms", type=limits, default=100.0, help=f"safe pose after this long without a {text}"
        )


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    hand = subparsers.add_parser(
        "hand",
        help="the bridge to a physical hand: check, run, rehearse (docs/hardware.md)",
        description="Motion capture in (Qualisys QTM RT), joint targets out (Dynamixel or UDP), with a watchdog.",
        allow_abbrev=False,
    )
    commands = hand.add_subparsers(dest="hand_command", metavar="COMMAND", required=True)

    check = commands.add_parser("check", help="connect, stream, print rates and status; moves nothing")
    check.add_argument("--qtm", type=_address(22223), required=True, metavar="HOST[:PORT]", help="QTM's RT server")
    check.add_argument("--seconds", type=interval(gt=0.0, le=600.0, what="seconds"), default=2.0)
    check.add_argument("--json", metavar="PATH", help="write the report as JSON")
    _add_driver_arguments(check)
    check.set_defaults(func=_cmd_check)

    run = commands.add_parser("run", help="the real-time loop on the hand")
    _add_loop_arguments(run)
    run.add_argument("--qtm", type=_address(22223), required=True, metavar="HOST[:PORT]", help="QTM's RT server")
    run.add_argument("--dry-run", action="store_true", help="plan and log what would be sent; send nothing")
    _add_driver_arguments(run)
    run.set_defaults(func=_cmd_run)

    rehearse = commands.add_parser(
        "rehearse", help="the whole bridge without hardware: fake QTM and Dynamixel on a simulated hand"
    )
    _add_loop_arguments(rehearse)
    rehearse.add_argument(
        "--plant", choices=("sim", "official", "perturbed"), default="sim", help="the simulated hand (default: sim)"
    )
    rehearse.add_argument("--plant-model-path", metavar="PATH", help="the authors' faive_hand.xml (--plant official)")
    rehearse.add_argument("--perturb", metavar="NAME=F,...", help="--plant perturbed: factors on our model's physics")
    rehearse.add_argument(
        "--marker-rate", type=interval(gt=0.0, le=1000.0, what="marker rate"), default=100.0, help="Hz (default: 100)"
    )
    add_marker_arguments(rehearse.add_argument_group("the simulated motion capture"))
    rehearse.add_argument("--tendon-model", metavar="FILE", help="tendon-model TOML (default: the shipped one)")
    rehearse.set_defaults(func=_cmd_rehearse)
    return hand


def _bridge(args: argparse.Namespace, **extra: object) -> BridgeOptions:
    options: dict = {"tendon_model": getattr(args, "tendon_model", None), **extra}
    if getattr(args, "qtm", None) is not None:
        options["qtm_host"], options["qtm_port"] = args.qtm
    for name in ("driver", "serial_port", "baudrate", "motor_ids"):
        if getattr(args, name, None) is not None:
            options[name] = getattr(args, name)
    if getattr(args, "udp", None) is not None:
        options["udp_host"], options["udp_port"] = args.udp
    if hasattr(args, "mocap_rate"):
        options["mocap_rate_hz"] = args.mocap_rate
    if hasattr(args, "safe_pose"):
        options["safe_pose"] = args.safe_pose
        options["max_joint_speed"] = args.max_joint_speed
        options["watchdog"] = WatchdogConfig(
            max_frame_age_s=args.max_frame_age_ms / 1e3,
            max_fit_age_s=args.max_fit_age_ms / 1e3,
            max_plan_age_s=args.max_plan_age_ms / 1e3,
        )
    return BridgeOptions(**options)


def _run_spec(args: argparse.Namespace) -> object:
    from dexmpc.runtime.spec import RunSpec

    check_hand_task(args.task)
    return RunSpec(
        args.task,
        axis=args.axis,
        duration=args.duration,
        seed=args.seed,
        weights_path=args.weights,
        hand_params=args.hand_params,
        realtime=True,
        feedback="markers",
        joint_feedback="ekf" if args.joint_feedback == "ekf" else False,
        nthread=args.nthread,
        log_path=args.log,
        lookahead=args.lookahead,
        ball_offset=args.ball_offset,
    )


def _guarded(command: object, args: argparse.Namespace) -> int:
    """Hardware errors: one line; exit 2 for a setup that cannot work, 1 for a device that failed mid-run."""
    try:
        return command(args)
    except HardwareFailure as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_FAILED
    except (HardwareError, ValueError) as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE


def _cmd_check(args: argparse.Namespace) -> int:
    return _guarded(_check, args)


def _check(args: argparse.Namespace) -> int:
    from dexmpc.hardware.session import check
    from dexmpc.models.scene import build_scene

    check_output_path(args.json, "JSON")
    report = check(_bridge(args), build_scene(), seconds=args.seconds)
    console = Console()
    mocap, tracker, driver = report["mocap"], report["tracker"], report["driver"]
    table = Table(title="hand check (nothing moved)")
    table.add_column("part")
    table.add_column("status")
    table.add_row("motion capture", f"{mocap['rate_hz']:.1f} Hz, {mocap['frames_received']} frames, "
                  f"{mocap['frames_lost']} lost, {mocap['reconnects']} reconnects")
    residual = tracker["rms_residual_mm"]
    table.add_row("tracker", f"{tracker['fits']}/{tracker['frames']} frames fitted"
                  + (f", median residual {residual:.2f} mm" if residual is not None else ""))
    if tracker["ball_offset_mm"] is not None:
        offset = ",".join(f"{v:.1f}" for v in tracker["ball_offset_mm"])
        table.add_row("ball offset", f"--ball-offset {offset} (if the ball lay on the palm)")
    table.add_row("driver", ", ".join(f"{k}={v}" for k, v in driver.items() if k not in ("actuators", "last_send")))
    console.print(table)
    if args.json:
        write_json(args.json, report)
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    return _guarded(_run, args)


def _run(args: argparse.Namespace) -> int:
    from dexmpc.hardware.session import run_hand

    check_output_path(args.json, "JSON")
    if args.log is None:  # a run on the hand always leaves its log
        stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
        args.log = str(Path(DEFAULT_LOG_DIR) / f"{args.task}-{stamp}.npz")
        try:
            Path(DEFAULT_LOG_DIR).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"cannot create {DEFAULT_LOG_DIR} for the run log: {exc.strerror or exc}") from None
    result = run_hand(_run_spec(args), _bridge(args, dry_run=args.dry_run))
    print(f"log: {args.log}")
    return _report(result, args)


def _cmd_rehearse(args: argparse.Namespace) -> int:
    return _guarded(_rehearse, args)


def _rehearse(args: argparse.Namespace) -> int:
    from dexmpc.hardware.rehearsal import WorldSpec
    from dexmpc.hardware.session import rehearse
    from dexmpc.plants.twin import PlantSpec

    check_output_path(args.json, "JSON")
    spec = _run_spec(args)
    plant = PlantSpec(args.plant, model_path=args.plant_model_path, perturb=args.perturb or {})
    plant.check_model_loads()
    world = WorldSpec(
        run={"task": args.task, "axis": args.axis, "seed": args.seed, "duration": args.duration, "plant": plant},
        marker_noise=marker_values(args),
        marker_rate_hz=args.marker_rate,
        motor_ids=args.motor_ids if getattr(args, "motor_ids", None) else BridgeOptions().motor_ids,
        tendon_model=args.tendon_model,
    )
    result = rehearse(spec, _bridge(args), world)
    return _report(result, args)


def _report(result: dict, args: argparse.Namespace) -> int:
    metrics = result["metrics"]
    table = Table(title=f"hand {args.hand_command} {args.task}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in metrics.items():
        table.add_row(key, f"{value:.3f}" if isinstance(value, float) else str(value))
    mocap = result["bridge"]["mocap"]
    table.add_row("frames received / lost", f"{mocap['frames_received']} / {mocap['frames_lost']}")
    if "rehearsal" in result:
        rehearsal = result["rehearsal"]
        table.add_row("frames sent / unaccounted", f"{rehearsal['frames_sent']} / {rehearsal['frames_unaccounted']}")
    table.add_row("watchdog trips", str(result["bridge"]["watchdog"]["trips"]))
    Console().print(table)
    if args.json:
        with interrupts_held():
            write_json(args.json, result)
    if result["interrupted"]:
        print(f"{PROG}: interrupted; the safe pose was sent", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0
