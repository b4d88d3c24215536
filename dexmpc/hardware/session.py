"""One session on a hand: `check` (connect, stream, report, move nothing), `run_hand` (the real-time
loop: motion capture -> tracker -> shadow -> planner -> watchdog -> driver) and `rehearse` (the same
loop against the rehearsal's world: fake QTM server and fake Dynamixel bus on a simulated hand)."""

from __future__ import annotations

import time as wallclock
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from dexmpc.hardware.errors import HardwareError, HardwareFailure
from dexmpc.hardware.watchdog import Watchdog, WatchdogConfig
from dexmpc.models.scene import Scene
from dexmpc.runtime.closed_loop import CONTROL_HZ

DEFAULT_MOTOR_IDS = tuple(range(1, 12))
DEFAULT_MAX_JOINT_SPEED = 40.0  # rad/s: any joint crosses its range in two control periods
SAFE_POSES = ("open", "initial")
DEFAULT_MOCAP_RATE_HZ = 30.0  # one frame per control period: the paper's 30 Hz injection
BUS_MAX_FAILURES = 10  # motor reads in a row without an answer -> the run fails (1 s at LIVENESS_READ_HZ)
LIVENESS_READ_HZ = 10.0  # motor reads without --joint-feedback ekf


@dataclass(frozen=True)
class BridgeOptions:
    """Where the motion capture and the driver are, and how the bridge guards the hand."""

    qtm_host: str = "127.0.0.1"
    qtm_port: int = 22223
    driver: str = "dynamixel"  # dynamixel | udp
    serial_port: str | None = None
    baudrate: int | None = None  # None: the driver's default
    motor_ids: tuple[int, ...] = DEFAULT_MOTOR_IDS
    udp_host: str = "127.0.0.1"
    udp_port: int | None = None
    dry_run: bool = False  # plan and log what would be sent, send nothing
    safe_pose: str | tuple[float, ...] = "open"
    max_joint_speed: float = DEFAULT_MAX_JOINT_SPEED
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    tendon_model: str | None = None
    connect_timeout_s: float = 2.0
    # frames per second asked of QTM (it decimates its capture); None: every frame it captures.
    # Each frame costs the tracker a fit in the control loop's thread.
    mocap_rate_hz: float | None = DEFAULT_MOCAP_RATE_HZ

    def describe(self) -> dict:
        out = {
            "qtm": f"{self.qtm_host}:{self.qtm_port}",
            "mocap_rate_hz": self.mocap_rate_hz,
            "driver": "dry-run" if self.dry_run else self.driver,
            "safe_pose": self.safe_pose if isinstance(self.safe_pose, str) else list(self.safe_pose),
            "max_joint_speed": self.max_joint_speed,
            "watchdog": self.watchdog.model_dump(),
        }
        if self.driver == "dynamixel":
            out.update(serial_port=self.serial_port, motor_ids=list(self.motor_ids))
        else:
            out.update(udp=f"{self.udp_host}:{self.udp_port}")
        return out


def hand_tasks() -> list[str]:
    """The tasks a hand runs: those without a simulated scenario (throws)."""
    from dexmpc.tasks.registry import get_task_class, task_names

    return [name for name in task_names() if not get_task_class(name).needs_scenario]


def check_hand_task(name: str) -> None:
    """ConfigError (one line) for a task a physical hand cannot run."""
    from dexmpc.cost.weights import ConfigError
    from dexmpc.tasks.registry import get_task_class

    if get_task_class(name).needs_scenario:
        raise ConfigError(f"hand: task {name!r} needs a simulated scenario; choose from {', '.join(hand_tasks())}")


def safe_pose(scene: Scene, initial_ctrl: np.ndarray, choice: str | Sequence[float]) -> np.ndarray:
    """The actuator commands of the safe pose: "open" (every joint at 0, the hand flat, inside the
    ranges), "initial" (the task's start pose) or explicit values (checked against the ranges)."""
    low, high = scene.ctrl_low, scene.ctrl_high
    if choice == "open":
        return np.clip(np.zeros(scene.nu), low, high)
    if choice == "initial":
        return np.asarray(initial_ctrl, dtype=float).copy()
    pose = np.asarray(choice, dtype=float)
    if pose.shape != (scene.nu,) or not np.isfinite(pose).all():
        raise ValueError(f"a safe pose needs {scene.nu} finite joint angles (got {pose.size})")
    outside = np.flatnonzero((pose < low) | (pose > high))
    if outside.size:
        i = int(outside[0])
        name = scene.model.actuator(i).name
        raise ValueError(f"safe pose: {name} = {pose[i]:g} is outside its range [{low[i]:g}, {high[i]:g}]")
    return pose


def build_bridge_driver(bridge: BridgeOptions, scene: Scene, *, reads_for_ekf: bool = False) -> tuple[Any, Any]:
    """The joint driver the options name, with the limiter (joint ranges, max joint speed), not
    started, and the hand's tendon-length measurement through it (None where the driver reads no
    motors). `reads_for_ekf`: read the motors' positions at the control rate (for the joint EKF)
    instead of LIVENESS_READ_HZ."""
    from dexmpc.hardware.drivers import DryRunDriver, TargetLimiter, build_driver, model_actuator_names

    limiter = TargetLimiter(scene.ctrl_low, scene.ctrl_high, bridge.max_joint_speed, 1.0 / CONTROL_HZ)
    names = model_actuator_names(scene.model)
    if bridge.dry_run:
        return DryRunDriver(actuator_names=names, limiter=limiter), None
    if bridge.driver == "dynamixel":
        if not bridge.serial_port:
            raise HardwareError("--driver dynamixel needs --serial-port (e.g. /dev/ttyUSB0)")
        try:
            import dynamixel_sdk  # noqa: F401 (the hardware extra)
        except ImportError:
            raise HardwareError(
                "the Dynamixel driver needs ROBOTIS' dynamixel-sdk: pip install 'dexmpc[hardware]'"
            ) from None
        from dexmpc.hardware.drivers.threaded import BusThread
        from dexmpc.hardware.tendons import TendonModel

        tendons = TendonModel.load(bridge.tendon_model)
        options: dict[str, Any] = {
            "ids": bridge.motor_ids,
            "max_failures": BUS_MAX_FAILURES,
            "to_motor": lambda q: tendons.motor_positions(tendons.lengths(q)),
            "from_motor": lambda m: tendons.angles(tendons.lengths_from_motor(m)),
        }
        if bridge.baudrate is not None:
            options["baudrate"] = bridge.baudrate
        driver = build_driver("dynamixel", port=bridge.serial_port, limiter=limiter, **options)
        # the bus's reads and writes in a thread of their own: the control loop never waits for them;
        # positions feed the EKF at the control rate, otherwise they only show the bus is alive
        read_hz = CONTROL_HZ if reads_for_ekf else LIVENESS_READ_HZ
        bus = BusThread(driver, read_period_s=1.0 / read_hz)

        def measure() -> np.ndarray | None:
            motor = bus.read_positions()  # None before the first read; a failed bus raises
            return None if motor is None else tendons.lengths_from_motor(motor)

        return bus, measure
    if bridge.driver == "udp":
        if bridge.udp_port is None:
            raise HardwareError("--driver udp needs --udp HOST:PORT (where the lab's controller listens)")
        return build_driver("udp", host=bridge.udp_host, port=bridge.udp_port, limiter=limiter), None
    return build_driver(bridge.driver), None  # unknown: its one-line error


def _connect_mocap(bridge: BridgeOptions) -> Any:
    from dexmpc.hardware.mocap import QtmClient

    return QtmClient(
        bridge.qtm_host, bridge.qtm_port, rate_hz=bridge.mocap_rate_hz, connect_timeout_s=bridge.connect_timeout_s
    ).start()


def check(bridge: BridgeOptions, scene: Scene, *, seconds: float = 2.0) -> dict:
    """Connect to the motion capture and the driver, stream for `seconds`, move nothing: the mocap's
    rate and losses, the tracker's fits on the frames, the driver's status."""
    from dexmpc.estimation.offset import offset_mm, offset_to_rest
    from dexmpc.sensing.markers import MARKER_RADIUS
    from dexmpc.sensing.tracker import BallTracker

    driver, _measure = build_bridge_driver(bridge, scene)
    driver.start(_actuators(scene))  # the serial port first: it fails fastest
    try:
        mocap = _connect_mocap(bridge)
        try:
            tracker = BallTracker(scene.options.ball_radius + MARKER_RADIUS)
            fits, frames, residuals, centres, last = 0, 0, [], [], None
            end = wallclock.monotonic() + seconds
            while wallclock.monotonic() < end:
                for frame in mocap.frames():
                    frames += 1
                    estimate = tracker.update(frame)
                    if estimate.fit is not None:
                        fits += 1
                        residuals.append(estimate.fit.rms_m)
                        centres.append(estimate.fit.centre)
                        last = estimate.position
                wallclock.sleep(0.02)
            stats = mocap.stats()
        finally:
            mocap.close()
        status = driver.status()
        if hasattr(driver, "read_positions"):
            motors = driver.read_positions()
            status["motor_positions_rad"] = None if motors is None else [float(v) for v in motors]
    finally:
        driver.close()
    return {
        "mocap": asdict(stats),
        "tracker": {
            "frames": frames,
            "fits": fits,
            "fit_rate": fits / frames if frames else 0.0,
            "rms_residual_mm": 1000.0 * float(np.median(residuals)) if residuals else None,
            "ball_position_m": None if last is None else [float(v) for v in last],
            # with the ball lying on the palm: the --ball-offset that puts it on the model's resting point
            "ball_offset_mm": offset_mm(offset_to_rest(scene, np.mean(centres, axis=0))) if centres else None,
        },
        "driver": status,
    }


def _actuators(scene: Scene) -> tuple[str, ...]:
    return tuple(scene.model.actuator(i).name for i in range(scene.nu))


def run_hand(spec: Any, bridge: BridgeOptions, *, world: Any = None) -> dict:
    """The real-time loop on a hand (`spec`: a RunSpec with feedback "markers"); returns the run's
    result (JSON-ready): the bridge's metrics (latency from a frame's capture to the command it led
    to, plan and observation ages), the watchdog's trips, the mocap's and the driver's counts, and,
    with `world` (a rehearsal), the task's metrics on the simulated hand. Ctrl-C (or SIGTERM) sends
    the safe pose before it returns, with "interrupted" set."""
    from dexmpc.hardware.plant import HardwarePlant
    from dexmpc.runtime.closed_loop import ClosedLoop, step_metrics
    from dexmpc.runtime.episode import environment_info, log_header, prepare
    from dexmpc.runtime.outputs import interrupts_held, to_jsonable

    check_hand_task(spec.task)
    run = prepare(spec)
    scene, task = run.scene, run.task
    pose = safe_pose(scene, task.initial_ctrl(), bridge.safe_pose)
    # bad options fail before anything connects
    driver, measure = build_bridge_driver(bridge, scene, reads_for_ekf=spec.joint_feedback == "ekf")
    recorder = None
    if spec.log_path is not None:
        from dexmpc.calibration.log import LogRecorder

        recorder = LogRecorder(scene, "markers", log_header(run))
    driver.start(_actuators(scene))
    try:
        mocap = _connect_mocap(bridge)
    except BaseException:
        driver.close()
        raise
    interrupted = False
    episode = None
    loop = None
    start = wallclock.perf_counter()
    try:
        plant = HardwarePlant(mocap, driver, task.initial_ctrl(), measure=measure)
        watchdog = Watchdog(pose, bridge.watchdog, frame_time=plant.frame_time)
        loop = ClosedLoop(
            task, run.planner, seed=spec.seed, nthread=spec.nthread, plant=plant, estimator=run.estimator,
            recorder=recorder, guard=watchdog, lookahead=run.lookahead,
        )
        if world is not None:
            world.go()
        try:
            episode = loop.run_realtime(run.duration)
        except KeyboardInterrupt:
            interrupted = True
        except HardwareError as exc:  # a device failed mid-run: the run failed (its log is kept)
            raise HardwareFailure(f"{exc} (after {plant.time:.1f} s)") from None
        finally:
            with interrupts_held():
                _send_safe_pose(driver, pose)
    finally:
        with interrupts_held():
            if world is not None:
                try:
                    _account_frames(mocap, world.pause_stream())
                except HardwareError:
                    pass  # the world is gone: rehearse reports it when it asks for the results
            driver.close()
            mocap.close()
            if loop is not None:
                loop.backend.close()
            if recorder is not None:
                recorder.save(spec.log_path)
    wall = wallclock.perf_counter() - start
    steps = episode.steps if episode is not None else loop.steps
    metrics = step_metrics(steps)
    metrics["safe_pose_steps"] = watchdog.tripped_steps
    config = {**run.config, "mode": "realtime", "plant": {"name": "hardware", "bridge": bridge.describe(),
                                                          "feedback": run.estimator.describe()}}
    result = {
        "task": spec.task,
        "metrics": metrics,
        "config": config,
        "timing": {
            "wall_time_s": wall,
            "planner_iterations": episode.planner_iterations if episode is not None else None,
            "control_steps": len(steps["iterations"]),
        },
        "bridge": {
            "mocap": asdict(mocap.stats()),
            "frames_used": plant.frames_seen,
            "driver": driver.status(),
            "watchdog": watchdog.summary(),
        },
        "interrupted": interrupted,
        "environment": environment_info(),
    }
    return to_jsonable(result)


def _account_frames(mocap: Any, sent: int, timeout_s: float = 2.0) -> None:
    """Wait (bounded) until every frame the rehearsal's server sent is received or counted lost."""
    end = wallclock.monotonic() + timeout_s
    while wallclock.monotonic() < end:
        stats = mocap.stats()
        if stats.frames_received + stats.frames_lost >= sent:
            return
        wallclock.sleep(0.01)


def _send_safe_pose(driver: Any, pose: np.ndarray, timeout_s: float = 1.0) -> None:
    """The safe pose to the hand, in as many control periods as the rate limit needs (at most
    `timeout_s`); a driver that no longer answers is left as it is."""
    period = 1.0 / CONTROL_HZ
    end = wallclock.monotonic() + timeout_s
    try:
        while True:
            driver.send(pose)
            last = driver.last_send["targets"] if driver.last_send else None
            if (last is not None and np.allclose(last, pose)) or wallclock.monotonic() >= end:
                return
            wallclock.sleep(period)
    except (HardwareError, OSError, ValueError):
        return


def rehearse(spec: Any, bridge: BridgeOptions, world_spec: Any) -> dict:
    """`run_hand` against the rehearsal's world (dexmpc/hardware/rehearsal.py): its fake QTM server
    and fake Dynamixel bus stand where the lab's are; the task's metrics come from the simulated hand."""
    from dexmpc.hardware.rehearsal import World

    with World(world_spec) as world:
        bridge = replace(bridge, qtm_port=world.qtm_port, serial_port=world.serial_port, driver="dynamixel")
        result = run_hand(spec, bridge, world=world)
        twin = world.finish()
    metrics = dict(twin["metrics"])
    metrics.update(result["metrics"])
    result["metrics"] = metrics
    mocap = result["bridge"]["mocap"]
    result["rehearsal"] = {
        "plant": world_spec.run.get("plant").describe() if world_spec.run.get("plant") is not None else {"name": "sim"},
        "simulated_s": twin["simulated_s"],
        "frames_sent": twin["frames_sent"],
        "frames_unaccounted": twin["frames_sent"] - mocap["frames_received"] - mocap["frames_lost"],
        "goals_received": twin["goals_received"],
        "twin_lag_ms_max": twin["twin_lag_ms_max"],
        "divergences": twin["divergences"],
        "drop_times_s": twin["drop_times"],
    }
    return result
