"""The run log `dexmpc run --log FILE.npz` writes and `dexmpc calibrate` reads.

One row per control step (30 Hz): the plant's time, the command sent, the observed ball position in
the hand frame (from the reference point above the drawing's palm, `Scene.reference_rest_pos`: the
``ball_target`` site, the ``ball_pos`` sensor's origin, unless a calibration moved the palm; NaN
where nothing was observed) and, where the plant gives them, the actuated joints' positions and velocities.
`segment` numbers the stretches of continuous motion: it goes up where the plant was re-posed or the
ball put back, and a replay never spans two segments.

The npz holds the arrays and ``header``, a JSON string: ``format`` (LOG_FORMAT), ``version``, the
task, the scene options, the plant's and the feedback's descriptions and ``fields`` (the measured
arrays in the file).

What "observed" means depends on the feedback: with ``--feedback markers``, the BallTracker's estimate
at the step (NaN before the first fit); otherwise the plant's true ``ball_pos`` sensor (a plant of the
planner's own model reports it as its last physics step left it, one timestep behind its state; a
twin's is computed at the state itself).
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dexmpc.cost.weights import ConfigError
from dexmpc.estimation.base import Estimate
from dexmpc.models.scene import Scene
from dexmpc.plants.base import Observation
from dexmpc.runtime.outputs import atomic_target, to_jsonable

LOG_FORMAT = "dexmpc-run-log"
LOG_VERSION = 1
LOG_SUFFIXES = (".npz",)
JOINT_FIELDS = ("hand_qpos", "hand_qvel")
REQUIRED_FIELDS = ("time", "ctrl", "ball_pos", "segment")


class LogRecorder:
    """Fed by the closed loop once per control step (`record`) and at every re-pose (`restart`);
    `save` writes the log. `header` is what the log says of the run (task, scene, plant, feedback)."""

    def __init__(self, scene: Scene, feedback: str, header: dict) -> None:
        self.scene = scene
        self.markers = feedback == "markers"
        self.header = dict(header)
        self._rows: dict[str, list[np.ndarray | float]] = {name: [] for name in (*REQUIRED_FIELDS, *JOINT_FIELDS)}
        self._segment = 0
        self._joints = True  # every observation so far had the joint sensors

    def restart(self) -> None:
        """The plant was re-posed or the ball put back: the motion so far does not continue."""
        self._segment += 1

    def record(self, time: float, ctrl: np.ndarray, obs: Observation, estimate: Estimate) -> None:
        """The step at `time`: `ctrl` sent, the ball as observed (see the module's doc)."""
        if self.markers:
            seen = math.isfinite(estimate.measured_at)
            ball = self.scene.sensor(estimate.sensordata, "ball_pos") if seen else np.full(3, np.nan)
        elif obs.sensordata is not None:
            ball = self.scene.sensor(obs.sensordata, "ball_pos")
        else:
            ball = np.full(3, np.nan)
        rows = self._rows
        rows["time"].append(float(time))
        rows["ctrl"].append(np.array(ctrl, dtype=float))
        rows["ball_pos"].append(np.array(ball, dtype=float) + self.scene.target_from_reference)
        rows["segment"].append(float(self._segment))
        if obs.sensordata is None:
            self._joints = False
        else:
            for name in JOINT_FIELDS:
                rows[name].append(np.array(self.scene.sensor(obs.sensordata, name), dtype=float))

    def arrays(self) -> dict[str, np.ndarray]:
        nu = self.scene.nu
        shapes = {"time": (0,), "ctrl": (0, nu), "ball_pos": (0, 3), "segment": (0,)}
        out = {
            name: np.asarray(self._rows[name], dtype=float) if self._rows[name] else np.zeros(shapes[name])
            for name in REQUIRED_FIELDS
        }
        out["segment"] = out["segment"].astype(np.int64)
        if self._joints and self._rows["hand_qpos"]:
            for name in JOINT_FIELDS:
                out[name] = np.asarray(self._rows[name], dtype=float)
        return out

    def save(self, path: str | Path) -> Path:
        """The log at `path`, atomically; ConfigError (one line) if it cannot be written."""
        arrays = self.arrays()
        header = {
            "format": LOG_FORMAT,
            "version": LOG_VERSION,
            **self.header,
            "control_hz": 30.0,
            "fields": sorted(arrays),
            "ball_observed_by": "tracker" if self.markers else "plant sensors",
        }
        path = Path(path).expanduser()
        try:
            with atomic_target(path) as tmp, open(tmp, "wb") as f:
                np.savez_compressed(f, header=np.array(json.dumps(to_jsonable(header))), **arrays)
        except OSError as exc:
            raise ConfigError(f"cannot write log {path}: {exc.strerror or exc}") from None
        return path


@dataclass(frozen=True)
class RunLog:
    """A log read back: `header` (dict) and the arrays (`joints` None where the log has none)."""

    path: Path
    header: dict
    time: np.ndarray  # (N,)
    ctrl: np.ndarray  # (N, nu)
    ball_pos: np.ndarray  # (N, 3), hand frame, NaN where not observed
    segment: np.ndarray  # (N,) int
    hand_qpos: np.ndarray | None = None  # (N, nu)
    hand_qvel: np.ndarray | None = None

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self.header.get("fields", ()))

    @property
    def has_joints(self) -> bool:
        return self.hand_qpos is not None and self.hand_qvel is not None

    @property
    def scene(self) -> dict:
        return dict(self.header.get("scene", {}))


def load_log(path: str | Path) -> RunLog:
    """A log written by `LogRecorder.save`; ConfigError (one line) for a file that is missing, not a
    dexmpc run log, of another version, or whose arrays do not fit together."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise ConfigError(f"log file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError):
        raise ConfigError(f"{path} is not a dexmpc run log (not an npz file)") from None
    try:
        header = json.loads(str(data.pop("header")))
    except (KeyError, ValueError):
        raise ConfigError(f"{path} is not a dexmpc run log (no header)") from None
    if not isinstance(header, dict) or header.get("format") != LOG_FORMAT:
        raise ConfigError(f"{path} is not a dexmpc run log (format is not {LOG_FORMAT!r})")
    if header.get("version") != LOG_VERSION:
        raise ConfigError(
            f"{path}: log version {header.get('version')!r} is not supported (this dexmpc reads {LOG_VERSION})"
        )
    missing = [name for name in REQUIRED_FIELDS if name not in data]
    if missing:
        raise ConfigError(f"{path}: the log lacks {', '.join(missing)}")
    n = len(data["time"])
    nu = data["ctrl"].shape[-1] if data["ctrl"].ndim == 2 else -1
    expected = {
        "time": (n,),
        "ctrl": (n, nu),
        "ball_pos": (n, 3),
        "segment": (n,),
        "hand_qpos": (n, nu),
        "hand_qvel": (n, nu),
    }
    for name, shape in expected.items():
        if name in data and data[name].shape != shape:
            raise ConfigError(f"{path}: the log's {name} has shape {data[name].shape}, expected {shape}")
    if n and np.any(np.diff(data["time"]) <= 0):
        raise ConfigError(f"{path}: the log's times do not increase")
    joints = {name: data[name].astype(float) for name in JOINT_FIELDS if name in data}
    return RunLog(
        path,
        header,
        data["time"].astype(float),
        data["ctrl"].astype(float),
        data["ball_pos"].astype(float),
        data["segment"].astype(np.int64),
        joints.get("hand_qpos"),
        joints.get("hand_qvel"),
    )
