"""The whole bridge on loopback (issue 20): the real QTM RT and Dynamixel SDKs against the fake QTM
server and the fake Dynamixel bus, the planner in real time, the watchdog and the faults it covers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

pytest.importorskip("qtm_rt", reason="the Qualisys SDK (qtm-rt, the 'hardware' extra) is not installed")
pytest.importorskip("dynamixel_sdk", reason="the Dynamixel SDK (dynamixel-sdk, the 'hardware' extra) is not installed")

from dexmpc.cli.main import main
from dexmpc.hardware.drivers.dynamixel import rad_to_ticks
from dexmpc.hardware.errors import HardwareFailure
from dexmpc.hardware.fake_dynamixel import FakeDynamixelBus
from dexmpc.hardware.fake_qtm import FakeQtmServer
from dexmpc.hardware.rehearsal import WorldSpec
from dexmpc.hardware.session import BridgeOptions, rehearse, run_hand, safe_pose
from dexmpc.hardware.tendons import TendonModel
from dexmpc.models.scene import build_scene
from dexmpc.runtime.spec import RunSpec
from dexmpc.sensing.markers import MarkerCapture, MarkerNoise

MOTOR_IDS = tuple(range(1, 12))
RUN_S = 3.0  # real seconds of each in-process run
FAULT_AT_S = 1.2  # when a fault starts, wall clock from the run's start (after the planner is going)
WAIT_S = 30.0


@pytest.fixture(scope="module")
def scene():
    return build_scene()


class BallMarkers:
    """A still ball on the palm's resting point, seen as QTM would see it; `outliers_from(t0, t1)`
    makes most points ghosts in that stretch of server time."""

    def __init__(self, centre: np.ndarray) -> None:
        self.centre = np.asarray(centre, dtype=float)
        self.normal = MarkerCapture(MarkerNoise(), seed=3)
        self.burst = MarkerCapture(MarkerNoise(outlier_fraction=0.6), seed=4)
        self.burst_window = (np.inf, np.inf)

    def __call__(self, frame: int, t: float) -> np.ndarray:
        low, high = self.burst_window
        capture = self.burst if low <= t < high else self.normal
        return capture.capture(t, self.centre, np.array([1.0, 0.0, 0.0, 0.0])).points


@pytest.fixture
def markers(scene) -> BallMarkers:
    return BallMarkers(scene.ball_rest_pos)


@pytest.fixture
def qtm(markers) -> Iterator[FakeQtmServer]:
    with FakeQtmServer(markers) as server:
        yield server


@pytest.fixture
def bus() -> Iterator[FakeDynamixelBus]:
    with FakeDynamixelBus(MOTOR_IDS, initial_ticks=0) as fake:
        yield fake


def _spec(duration: float = RUN_S) -> RunSpec:
    return RunSpec("rolling", axis="-y", duration=duration, seed=0, realtime=True, feedback="markers", nthread=2)


def _bridge(qtm: FakeQtmServer, bus: FakeDynamixelBus) -> BridgeOptions:
    return BridgeOptions(qtm_port=qtm.port, serial_port=bus.port, motor_ids=MOTOR_IDS)


def _at(seconds: float, action: Callable[[], None]) -> threading.Timer:
    timer = threading.Timer(seconds, action)
    timer.daemon = True
    timer.start()
    return timer


def _trips(result: dict) -> list[dict]:
    return [e for e in result["bridge"]["watchdog"]["events"] if e["kind"] == "trip"]


def test_a_stopped_marker_stream_sends_the_safe_pose_then_control_resumes(qtm, bus) -> None:
    _at(FAULT_AT_S, qtm.pause)
    _at(FAULT_AT_S + 0.5, qtm.resume)
    result = run_hand(_spec(), _bridge(qtm, bus))
    events = result["bridge"]["watchdog"]["events"]
    stopped = [i for i, e in enumerate(events) if e["kind"] == "trip" and "no marker frame" in " ".join(e["reasons"])]
    assert stopped and any(e["kind"] == "resume" for e in events[stopped[0] :])


def test_a_burst_of_ghost_points_keeps_the_track(qtm, bus, markers) -> None:
    markers.burst_window = (FAULT_AT_S, FAULT_AT_S + 0.5)  # server time ~ wall time since its start
    result = run_hand(_spec(), _bridge(qtm, bus))
    # frames kept coming but gave no fit (a stall of the stream itself, e.g. a loaded machine, says
    # "no marker frame" too and is not the tracker's doing)
    lost_track = [
        e for e in _trips(result)
        if any("tracker" in r for r in e["reasons"]) and not any("marker frame" in r for r in e["reasons"])
    ]
    assert lost_track == []


def test_a_killed_and_restarted_mocap_server_is_reconnected(qtm, bus, markers) -> None:
    port = qtm.port
    restarted: list[FakeQtmServer] = []
    _at(FAULT_AT_S, qtm.stop)
    _at(FAULT_AT_S + 0.4, lambda: restarted.append(FakeQtmServer(markers, port=port).start()))
    try:
        result = run_hand(_spec(), _bridge(qtm, bus))
    finally:
        for server in restarted:
            server.stop()
    assert result["bridge"]["mocap"]["reconnects"] == 1


def test_a_driver_that_stops_answering_fails_the_run(qtm, bus) -> None:
    _at(FAULT_AT_S, bus.stop_answering)
    with pytest.raises(HardwareFailure):
        run_hand(_spec(duration=10.0), _bridge(qtm, bus))


def test_a_dry_run_moves_no_motor(qtm, bus, scene) -> None:
    from dataclasses import replace

    run_hand(_spec(duration=1.0), replace(_bridge(qtm, bus), dry_run=True))
    assert all(bus.goal_ticks(i) == 0 for i in MOTOR_IDS)


def _ctrl_c_reaches_it() -> None:
    """The child's SIGINT as in a terminal: under a background job (CI started with `&`) it
    inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_sends_the_safe_pose_before_exit(qtm, bus, scene, tmp_path) -> None:
    out = tmp_path / "run.json"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    command = [sys.executable, "-m", "dexmpc", "hand", "run", "rolling", "--qtm", f"127.0.0.1:{qtm.port}",
               "--serial-port", bus.port, "--duration", "60", "--nthread", "2", "--json", str(out),
               "--log", str(tmp_path / "run.npz")]
    proc = subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=_ctrl_c_reaches_it
    )
    try:
        deadline = time.monotonic() + WAIT_S
        while bus.packets_seen < 200 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        proc.wait(WAIT_S)
    finally:
        proc.kill()
    tendons = TendonModel.load()
    pose = safe_pose(scene, np.zeros(scene.nu), "open")
    expected = rad_to_ticks(tendons.motor_positions(tendons.lengths(pose)))
    assert (proc.returncode, [bus.goal_ticks(i) for i in MOTOR_IDS]) == (130, [int(t) for t in expected])


def test_a_rehearsal_counts_every_frame(tmp_path) -> None:
    """The whole bridge: world process (our model, fake QTM, fake bus) -> client -> tracker ->
    shadow -> planner -> driver; every frame the server sent was received or counted lost."""
    world = WorldSpec(run={"task": "rolling", "axis": "-y", "seed": 0}, motor_ids=MOTOR_IDS)
    result = rehearse(_spec(), BridgeOptions(motor_ids=MOTOR_IDS), world)
    assert result["rehearsal"]["frames_unaccounted"] == 0 and result["rehearsal"]["frames_sent"] > 0


def test_a_rehearsal_reports_the_latency_from_capture_to_command(tmp_path) -> None:
    out = tmp_path / "rehearse.json"
    assert main(["hand", "rehearse", "rolling", "--duration", str(RUN_S), "--nthread", "2", "--json", str(out)]) == 0
    metrics = json.loads(out.read_text())["metrics"]
    assert 0.0 < metrics["latency_ms_median"] <= metrics["latency_ms_p99"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["hand", "check", "--qtm", "127.0.0.1:abc"], "is not a number"),
        (["hand", "check", "--qtm", "127.0.0.1", "--driver", "bogus"], "invalid choice: 'bogus'"),
        (["hand", "check", "--qtm", "127.0.0.1:1", "--serial-port", "/dev/dexmpc-no-such-device"],
         "cannot open serial port /dev/dexmpc-no-such-device"),
        (["hand", "check", "--qtm", "127.0.0.1:1", "--driver", "udp", "--udp", "127.0.0.1:9"],
         "cannot reach QTM at 127.0.0.1:1"),
        (["hand", "run", "catching", "--qtm", "127.0.0.1", "--dry-run"], "needs a simulated scenario"),
    ],
)
def test_bad_hardware_input_is_one_line_and_exit_2(argv, message, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and err.startswith("dexmpc: error:")


def test_hand_check_reports_fits_and_motors_and_moves_nothing(qtm, bus, tmp_path) -> None:
    out = tmp_path / "check.json"
    argv = ["hand", "check", "--qtm", f"127.0.0.1:{qtm.port}", "--serial-port", bus.port, "--seconds", "1",
            "--json", str(out)]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    moved = [bus.goal_ticks(i) for i in MOTOR_IDS if bus.goal_ticks(i) != 0]
    assert (report["tracker"]["fits"] > 0, len(report["driver"]["motor_positions_rad"]), moved) == (True, 11, [])


def test_a_run_on_the_hand_always_leaves_its_log(qtm, bus, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    argv = ["hand", "run", "rolling", "--qtm", f"127.0.0.1:{qtm.port}", "--serial-port", bus.port,
            "--duration", "1", "--dry-run"]
    assert main(argv) == 0
    assert len(list((tmp_path / "runs" / "hand").glob("rolling-*.npz"))) == 1


def test_without_the_dynamixel_sdk_the_driver_says_which_extra(monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "dynamixel_sdk", None)  # import fails as if not installed
    assert main(["hand", "check", "--qtm", "127.0.0.1:1", "--serial-port", "/dev/ttyUSB0"]) == 2
    assert "pip install 'dexmpc[hardware]'" in capsys.readouterr().err


def test_hand_check_reports_the_ball_offset_of_a_ball_lying_higher(scene, bus, tmp_path) -> None:
    """The ball lies 5 mm higher on the hand's palm than on the model's: --ball-offset 0,0,-5."""
    higher = BallMarkers(scene.ball_rest_pos + scene.hand_to_world @ np.array([0.0, 0.0, 0.005]))
    out = tmp_path / "check.json"
    with FakeQtmServer(higher) as server:
        argv = ["hand", "check", "--qtm", f"127.0.0.1:{server.port}", "--serial-port", bus.port, "--seconds", "1",
                "--json", str(out)]  # fmt: skip
        assert main(argv) == 0
    offset = json.loads(out.read_text())["tracker"]["ball_offset_mm"]
    np.testing.assert_allclose(offset, [0.0, 0.0, -5.0], atol=0.5)
