"""`dexmpc bench gui`: what the GUI costs the planner, how fast the page is updated, and how soon a
weight typed in the page reaches the planner (issue 21).

Three measurements, one after the other, on the task's defaults in real time:
1. the planner's iterations per second without a GUI;
2. the same with the GUI serving a client: a separate process speaking viser's websocket protocol
   (as a browser does: it receives every update), so the client's own work is not in this process;
3. meanwhile the client types a new weight every `CHANGE_EVERY_S` into the page's field; each
   change's latency is from the client sending it to the planner's first cost evaluation with
   it (Objective.in_use_since), on the machine's monotonic clock, which both processes share.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from dexmpc.runtime.closed_loop import CONTROL_HZ
from dexmpc.runtime.episode import closed_loop, prepare
from dexmpc.runtime.spec import RunSpec

CHANGE_EVERY_S = 0.5  # the client types a weight this often
WEIGHT = "orientation"  # the weight the client types (its values alternate around the default)
USED_POLL_S = 0.001  # how often the bench looks whether the planner has used a new weight set
SETTLE_S = 1.0  # seconds of a run left out before measuring (start-up)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def planner_rate_without_gui(spec: RunSpec, seconds: float) -> float:
    """The planner's iterations per second in real time, no GUI."""
    loop = closed_loop(prepare(spec), spec)
    try:
        episode = loop.run_realtime(SETTLE_S + seconds)
    finally:
        loop.close()
    iterations = np.asarray(episode.steps["iterations"])
    return float(iterations[round(SETTLE_S * CONTROL_HZ) :].sum() / seconds)


def bench_gui(task: str, seconds: float = 20.0, nthread: int | None = None, options: dict | None = None,
              on_progress: Callable[[str], None] | None = None) -> dict:  # fmt: skip
    """The three measurements (see the module's doc) on `task` with its `options` (its `axis`
    among them) as a JSON-ready dict."""
    from dexmpc.gui.app import GuiSession

    say = on_progress or (lambda _: None)
    options = dict(options or {})
    spec = RunSpec(task, axis=options.pop("axis", None), task_options=options, realtime=True, nthread=nthread)
    say("planner without the GUI")
    base = planner_rate_without_gui(spec, seconds)
    say("planner with the GUI and a client")
    session = GuiSession(spec, port=_free_port()).start()
    arrivals: list[tuple[float, float | None]] = []  # per change: when it arrived, when it was first used
    number = session.weight_handles[WEIGHT]["number"]

    def watch(_event: object) -> None:
        """After the GUI's own callback (it set the weight): when the change arrived, and when the
        planner first evaluated the set it made (looked for until the next change is due)."""
        arrived, objective = time.perf_counter(), session.task.objective
        cost = objective.cost
        while (used := objective.in_use_since(cost)) is None and time.perf_counter() - arrived < 0.8 * CHANGE_EVERY_S:
            time.sleep(USED_POLL_S)
        arrivals.append((arrived, used))

    number.on_update(watch)
    default = float(number.value)
    values = [default * (1.5 if i % 2 == 0 else 1.0) for i in range(max(1, int(seconds / CHANGE_EVERY_S)))]
    try:
        time.sleep(SETTLE_S)
        iterations0, views0, t0 = sum(session.loop.steps["iterations"]), session.view_updates, time.perf_counter()
        client = subprocess.run(
            [sys.executable, "-m", "dexmpc.gui.bench", str(session.port), number._impl.uuid, json.dumps(values)],
            capture_output=True, text=True, timeout=seconds + 60, env={**os.environ},
        )  # fmt: skip
        elapsed = time.perf_counter() - t0
        iterations = sum(session.loop.steps["iterations"]) - iterations0
        views = session.view_updates - views0
        if client.returncode != 0:
            raise RuntimeError(f"the websocket client failed: {client.stderr.strip().splitlines()[-1:]}")
        report = json.loads(client.stdout)
        latencies, delivered = [], []
        for (sent, _value), (arrived, used) in zip(report["sent"], arrivals, strict=False):
            delivered.append(arrived - sent)
            if used is not None:
                latencies.append(used - sent)
        with_gui = iterations / elapsed
    finally:
        session.close()
    period_ms = 1e3 / CONTROL_HZ
    lat = np.asarray(latencies) * 1e3
    return {
        "task": task,
        "seconds": seconds,
        "planner_it_per_s_without_gui": base,
        "planner_it_per_s_with_gui": with_gui,
        "planner_rate_kept": with_gui / base if base else 0.0,
        "view_hz": views / elapsed,
        "websocket_messages_received": report["received"],
        "weight_changes_sent": len(report["sent"]),
        "weight_changes_used": len(latencies),
        "delivery_ms_median": float(np.median(delivered) * 1e3) if delivered else None,
        "weight_latency_ms_median": float(np.median(lat)) if lat.size else None,
        "weight_latency_ms_max": float(lat.max()) if lat.size else None,
        "control_period_ms": period_ms,
        "weight_changes_within_one_period": float(np.mean(lat <= period_ms)) if lat.size else 0.0,
    }


async def _client(port: int, uuid: str, values: list[float]) -> dict:
    """A browser's part: receive every update; type `values` into the field `uuid`, one per
    CHANGE_EVERY_S. Returns the send times (perf_counter) and the messages received."""
    import msgspec
    import viser
    import websockets

    received = 0
    sent: list[tuple[float, float]] = []
    protocol = f"viser-v{viser.__version__}"
    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None, subprotocols=[protocol]) as ws:

        async def receive() -> None:
            nonlocal received
            async for _message in ws:
                received += 1

        reader = asyncio.create_task(receive())
        # viser counts a client as connected from its first camera message, as a browser sends it
        camera = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.3, 0.0, 0.2),
                  "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640,
                  "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0)}  # fmt: skip
        await ws.send(msgspec.msgpack.encode(camera))
        for value in values:
            await asyncio.sleep(CHANGE_EVERY_S)
            message = {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}
            sent.append((time.perf_counter(), value))
            await ws.send(msgspec.msgpack.encode(message))
        await asyncio.sleep(CHANGE_EVERY_S)
        reader.cancel()
    return {"sent": sent, "received": received}


if __name__ == "__main__":  # the client process: PORT UUID VALUES_JSON
    result = asyncio.run(_client(int(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])))
    print(json.dumps(result))
