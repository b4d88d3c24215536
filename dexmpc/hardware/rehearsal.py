"""The world of `dexmpc hand rehearse`: a simulated hand behind the same hardware a lab has.

A separate process (so its physics does not share the controller's interpreter) runs:
- a twin plant (the authors' MJCF, our model perturbed, or our own) stepped on the wall clock;
- a fake Dynamixel bus on a pseudo-terminal: the goal positions the controller's driver writes go
  back through the tendon model (motor positions -> tendon lengths -> joint angles) into the
  twin's actuators;
- a fake QTM RT server streaming the twin ball's markers (noise, occlusion, ghosts, as
  `MarkerCapture` makes them) at the motion-capture rate;
- the task's bookkeeping on the twin's true sensors: a dropped ball is put back, and the task's
  metrics are computed at the end, on the twin, as a lab would measure them by hand.

`World` starts the process and talks to it over a pipe: `start()` -> the QTM port and the serial
device, `go()` starts the clock, `finish()` -> the metrics and the counts.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time as wallclock
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dexmpc.hardware.errors import HardwareError

CONTROL_PERIOD_S = 1.0 / 30.0
START_TIMEOUT_S = 60.0  # building the twin's scene and the fakes


@dataclass(frozen=True)
class WorldSpec:
    """What the rehearsal's world simulates (plain data: it crosses to the world's process)."""

    run: dict[str, Any]  # RunSpec keyword arguments of the task on the twin (task, axis, seed, plant, ...)
    marker_noise: dict[str, Any] = field(default_factory=dict)  # MarkerNoise fields
    marker_rate_hz: float = 100.0
    motor_ids: tuple[int, ...] = ()
    tendon_model: str | None = None  # a tendon-model TOML (None: the package's)


def _world_main(conn: Any, spec: WorldSpec) -> None:
    try:
        _World(conn, spec).run()
    except BaseException as exc:  # the parent reports it
        conn.send({"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()})


class _World:
    def __init__(self, conn: Any, spec: WorldSpec) -> None:
        from dexmpc.hardware.fake_dynamixel import FakeDynamixelBus
        from dexmpc.hardware.fake_qtm import FakeQtmServer
        from dexmpc.hardware.tendons import TendonModel
        from dexmpc.runtime.episode import prepare
        from dexmpc.runtime.spec import RunSpec
        from dexmpc.sensing.markers import MarkerCapture, MarkerNoise
        from dexmpc.tasks.base import EpisodeLog

        self.conn = conn
        run = prepare(RunSpec(**spec.run))
        self.task, self.plant = run.task, run.plant
        self.scene = self.plant.scene
        self.plant.reset(np.random.default_rng(int(spec.run.get("seed", 0)) + 1))
        self.log = EpisodeLog()
        self.tendons = TendonModel.load(spec.tendon_model)
        self.lock = threading.Lock()
        self.pending: np.ndarray | None = None
        self.last_targets: np.ndarray | None = None
        self.goals = 0
        self.pose = self.plant.data.qpos[self.scene.ball_qpos].copy()
        self.capture = MarkerCapture(
            MarkerNoise(**spec.marker_noise),
            ball_radius=self.scene.options.ball_radius,
            seed=int(spec.run.get("seed", 0)) + 7,
        )
        self.qtm = FakeQtmServer(self._markers, rate_hz=spec.marker_rate_hz)
        # motors at tick 0: the hand straight, q = 0 (the driver holds them there until its first command)
        self.bus = FakeDynamixelBus(spec.motor_ids, initial_ticks=0, on_goal=self._on_goal)

    def _on_goal(self, ids: Any, positions: np.ndarray) -> None:
        """The driver wrote goal positions (motor rad): the joint targets they mean."""
        lengths = self.tendons.lengths_from_motor(np.asarray(positions, dtype=float))
        targets = self.tendons.angles(lengths, q0=self.last_targets)  # warm start: a step or two
        self.last_targets = targets
        with self.lock:
            self.pending = targets
            self.goals += 1

    def _markers(self, frame: int, t: float) -> np.ndarray:
        with self.lock:
            pose = self.pose.copy()
        return self.capture.capture(t, pose[:3], pose[3:]).points

    def run(self) -> None:
        self.qtm.start()
        self.conn.send({"qtm_port": self.qtm.port, "serial_port": self.bus.port})
        message = self.conn.recv()
        if message != "go":
            return
        t0 = wallclock.monotonic()
        next_log = 0.0
        plant, task = self.plant, self.task
        worst_lag = 0.0  # how far the twin's clock fell behind the wall clock (s)
        timestep = float(plant.model.opt.timestep)
        while True:
            if self.conn.poll():
                if self.conn.recv() != "pause":
                    break  # "stop"
                self.qtm.pause()  # the controller counts what it got against what was sent
                self.conn.send({"frames_sent": int(self.qtm.frames_sent)})
            now = wallclock.monotonic() - t0
            worst_lag = max(worst_lag, now - plant.time)
            with self.lock:
                pending, self.pending = self.pending, None
            if pending is not None:
                plant.apply(pending)
            plant.advance_to(now)
            with self.lock:
                self.pose = plant.data.qpos[self.scene.ball_qpos].copy()
            if plant.time >= next_log - 1e-9:
                obs = plant.observe()
                drop = task.drop_event(obs.sensordata, obs.time) if task.handles_drops else None
                if drop is not None:
                    self.log.add_drop(drop)
                    plant.replace_ball()
                    obs = plant.observe()
                self.log.times.append(obs.time)
                self.log.sensordata.append(obs.sensordata)
                self.log.term_costs.append({})
                next_log += CONTROL_PERIOD_S
            # until the next physics step is due (the twin runs a step behind the wall clock at most)
            wallclock.sleep(max(0.0, plant.time + timestep - (wallclock.monotonic() - t0)))
        duration = plant.time
        metrics = task.metrics(self.log, duration) if self.log.times else {}
        self.qtm.stop()
        self.bus.close()
        self.conn.send(
            {
                "metrics": metrics,
                "simulated_s": duration,
                "frames_sent": int(self.qtm.frames_sent),
                "goals_received": self.goals,
                "divergences": plant.divergences,
                "twin_lag_ms_max": 1000.0 * worst_lag,
                "drop_times": [float(t) for t in self.log.drop_times],
            }
        )


class World:
    """The rehearsal's world process (see the module's doc); a context manager."""

    def __init__(self, spec: WorldSpec) -> None:
        self.spec = spec
        context = mp.get_context("spawn")
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_world_main, args=(child, spec), daemon=True)
        self.ports: dict[str, Any] = {}

    def __enter__(self) -> World:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _receive(self, timeout: float) -> dict:
        if not self.conn.poll(timeout):
            raise HardwareError(f"the rehearsal's world did not answer within {timeout:g} s")
        try:
            message = self.conn.recv()
        except EOFError:
            raise HardwareError(f"the rehearsal's world exited (code {self.process.exitcode})") from None
        if "error" in message:
            raise HardwareError(f"the rehearsal's world failed: {message['error']}")
        return message

    def start(self) -> World:
        """Start the process; returns once its fake QTM server and Dynamixel bus are up."""
        self.process.start()
        self.ports = self._receive(START_TIMEOUT_S)
        return self

    @property
    def qtm_port(self) -> int:
        return int(self.ports["qtm_port"])

    @property
    def serial_port(self) -> str:
        return str(self.ports["serial_port"])

    def go(self) -> None:
        """The world's clock starts (the twin begins to move)."""
        self.conn.send("go")

    def pause_stream(self) -> int:
        """The fake QTM server stops streaming; the frames it sent in all."""
        self.conn.send("pause")
        return int(self._receive(10.0)["frames_sent"])

    def finish(self) -> dict:
        """Stop the world; its metrics on the twin and its counts."""
        self.conn.send("stop")
        return self._receive(30.0)

    def close(self) -> None:
        if self.process.is_alive():
            self.process.terminate()
        self.process.join(5.0)
