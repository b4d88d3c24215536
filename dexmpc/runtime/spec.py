"""What one run is: `RunSpec`, built (and validated) once by whoever starts a run -- the `run`
command, an eval episode, a search evaluation, a VLM adaptation round, the benchmark -- and
handed to `run_task`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from dexmpc.cost.weights import ConfigError, CostConfig
from dexmpc.estimation import FEEDBACK_MODES
from dexmpc.estimation.offset import check_offset
from dexmpc.hardware.ekf import JointEKFConfig
from dexmpc.planners.sampling import check_lookahead
from dexmpc.plants.twin import PlantSpec
from dexmpc.runtime.closed_loop import CONTROL_HZ
from dexmpc.runtime.outputs import check_output_path
from dexmpc.sensing.markers import MarkerNoise
from dexmpc.sensing.tracker import TrackerConfig
from dexmpc.tasks.registry import get_task_class

DEFAULT_DURATION_S = 120.0  # simulated seconds when neither the caller nor the task says
MAX_DURATION_S = 24 * 3600.0  # simulated seconds; longer is a typo, not an experiment
SEED_LIMIT = 2**32  # a run's seed: 0 .. 2**32 - 1, what numpy's and Optuna's seeds take


@dataclass(frozen=True)
class RunSpec:
    """One run of `task`; construction validates it (TaskError / ConfigError, one line) and checks
    the video output can be written, so a bad spec fails before anything is built.

    axis: the task's ``axis`` option (None: the task's default; tasks without an axis reject it).
    duration: simulated seconds; None: the task's ``max_duration`` (catching: time enough for all
      its throws; the run ends when they are done), or DEFAULT_DURATION_S for tasks without one.
    model / model_path: the hand model, "ours" or "official" (model_path: the official MJCF).
    weights_path: a weights TOML merged over the task's default cost.
    cost: a validated cost config to use instead of the task default (wins over weights_path).
    task_options: extra keyword options for the task (e.g. {"throws": 100}); axis goes in `axis`.
    planner: planner settings over the task's defaults: `name` (ps, mppi, cem) and its parameters
      (e.g. {"sigma": 0.2} or {"name": "cem", "num_elites": 4});
      shared_noise_actuators may name actuators ("index_mcp,index_pip", a list, or "all").
    realtime: planner in a thread on the wall clock instead of one iteration per control step.
    plant: which plant the controller acts on (PlantSpec: the planner's own model by default, or a
      twin); its `markers` set the motion-capture noise.
    feedback: "full" (the plant's whole state) or "markers" (the paper's sensing: the ball's
      position from the markers injected into the planner's shadow simulation; the plant then
      captures markers, with MarkerNoise() unless plant.markers says otherwise).
    joint_feedback: with feedback "markers", copy the plant's joint angles into the shadow (True,
      diagnosis), or "ekf": estimate them from the plant's tendon lengths (the plant then reports
      them, with JointEKFConfig's length noise unless plant.tendon_noise_m says otherwise).
    tracker: the BallTracker's settings (None: its defaults), with feedback "markers".
    nthread: rollout threads (None: CPU count).
    viewer: also show the plant in a passive MuJoCo viewer, if one can open.
    video_path: an MP4 of the "side" camera, `video_fps` frames per simulated second.
    keep_frames: keep the last N rendered frames in ``log.frames`` (for a vision model); renders
      even without video_path.
    video_size: (width, height) of rendered frames.
    video_fps: frames per second rendered (video and kept frames); a divisor of the 30 Hz control rate.
    record_from_s: render (video and kept frames) only from this simulated time on.
    hand_params: our model's parameters to plan on (a HandCalibration, or the path of a
      hand-parameter TOML, dexmpc/calibration/params.py; None: the P0 defaults); model "ours" only.
    log_path: write the run log (dexmpc/calibration/log.py, an .npz) there.
    lookahead: real time only: plan from the estimate predicted ahead by this many seconds (the
      nominal's actions applied on the planner's model), or "auto" (to the send the plan will first
      make, given how long iterations take and when the sends are); None: from the estimate itself.
    ball_offset: with feedback "markers": added to every tracked ball position, in the palm frame,
      metres (x, y, z), or "measure": measured on the plant before the run, with the ball placed on
      its palm (dexmpc/estimation/offset.py); None: positions pass unchanged.
    """

    task: str
    axis: str | None = None
    duration: float | None = None
    seed: int = 0
    model: Literal["ours", "official"] = "ours"
    model_path: str | None = None
    weights_path: str | Path | None = None
    cost: CostConfig | None = None
    task_options: dict[str, Any] = field(default_factory=dict)
    planner: dict[str, Any] = field(default_factory=dict)
    realtime: bool = False
    plant: PlantSpec = field(default_factory=PlantSpec)
    feedback: str = "full"
    joint_feedback: bool | Literal["ekf"] = False
    tracker: TrackerConfig | None = None
    nthread: int | None = None
    viewer: bool = False
    video_path: Path | None = None
    keep_frames: int = 0
    video_size: tuple[int, int] = (640, 480)
    video_fps: int = 30
    record_from_s: float = 0.0
    hand_params: Any = None
    log_path: Path | None = None
    lookahead: float | str | None = None
    ball_offset: Any = None

    def __post_init__(self) -> None:
        get_task_class(self.task)  # bad names fail before anything is built
        duration = self.duration
        if duration is not None and (
            not isinstance(duration, int | float) or not math.isfinite(duration) or duration <= 0
        ):
            raise ConfigError(f"duration must be a positive, finite number of seconds (got {duration})")
        if duration is not None and duration > MAX_DURATION_S:
            raise ConfigError(f"duration must be at most {MAX_DURATION_S:g} s (24 h simulated; got {duration:g})")
        if self.model != "official" and self.model_path:
            raise ConfigError("a model path is only used with the official model (--model official)")
        if self.feedback not in FEEDBACK_MODES:
            raise ConfigError(f"unknown feedback {self.feedback!r}; choose from {', '.join(FEEDBACK_MODES)}")
        if self.joint_feedback not in (False, True, "ekf"):
            raise ConfigError(f"joint feedback must be none, true or ekf (got {self.joint_feedback!r})")
        if self.joint_feedback and self.feedback != "markers":
            raise ConfigError("joint feedback is only used with --feedback markers (full feedback has the joints)")
        if self.ball_offset is not None:
            if self.feedback != "markers":
                raise ConfigError("a ball offset is only used with --feedback markers (full feedback maps the palm)")
            if not (isinstance(self.ball_offset, str) and self.ball_offset == "measure"):
                try:
                    object.__setattr__(self, "ball_offset", tuple(check_offset(self.ball_offset)))
                except (TypeError, ValueError) as exc:
                    raise ConfigError(str(exc)) from None
        if self.feedback == "markers" and self.plant.markers is None:
            object.__setattr__(self, "plant", replace(self.plant, markers=MarkerNoise()))
        if self.joint_feedback == "ekf" and self.plant.tendon_noise_m is None:
            object.__setattr__(self, "plant", replace(self.plant, tendon_noise_m=JointEKFConfig().length_std_m))
        from dexmpc.media.video import VIDEO_SUFFIXES  # deferred: imageio, only when a spec is built

        check_output_path(self.video_path, "video", VIDEO_SUFFIXES)
        from dexmpc.calibration.log import LOG_SUFFIXES  # deferred: calibration imports the runtime
        from dexmpc.calibration.params import HandCalibration, load_hand_params

        check_output_path(self.log_path, "log", LOG_SUFFIXES)
        if self.log_path is not None:
            object.__setattr__(self, "log_path", Path(self.log_path).expanduser())
        if self.hand_params is not None:
            if self.model != "ours":
                raise ConfigError("--hand-params sets our model's parameters (not with --model official)")
            if not isinstance(self.hand_params, HandCalibration):
                object.__setattr__(self, "hand_params", load_hand_params(self.hand_params))
        if self.lookahead is not None:
            if not self.realtime:
                raise ConfigError("a lookahead is only used in real time (--realtime)")
            try:
                check_lookahead(self.lookahead)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        if not isinstance(self.video_fps, int) or self.video_fps <= 0 or round(CONTROL_HZ) % self.video_fps:
            raise ConfigError(f"video fps must divide the {CONTROL_HZ:g} Hz control rate (got {self.video_fps})")
        # own copies: the caller's dicts and paths can change without changing this spec
        object.__setattr__(self, "task_options", dict(self.task_options or {}))
        object.__setattr__(self, "planner", dict(self.planner or {}))
        if self.video_path is not None:
            object.__setattr__(self, "video_path", Path(self.video_path).expanduser())
        object.__setattr__(self, "video_size", tuple(self.video_size))

    @property
    def options(self) -> dict[str, Any]:
        """The task's keyword options: task_options with the axis, when given."""
        return {**self.task_options, **({"axis": self.axis} if self.axis is not None else {})}

    @property
    def renders(self) -> bool:
        return self.video_path is not None or self.keep_frames > 0


def environment_record(
    plant: PlantSpec | None = None,
    feedback: str = "full",
    joint_feedback: bool | str = False,
    hand_params: str | Path | None = None,
    ball_offset: Any = None,
) -> dict[str, Any]:
    """Where a run happens -- the plant, what the planner is fed, the model it plans on -- as
    JSON-able data, for callers that start runs elsewhere (a search's workers) and record the
    settings (a study); {} for the default (our own model as the plant, full state). Paths are made
    absolute, so a worker in another folder finds the same files."""
    record: dict[str, Any] = {}
    if plant is not None and plant.name != "sim":
        record["plant"] = {
            "name": plant.name,
            **({"model_path": str(Path(plant.model_path).expanduser().resolve())} if plant.model_path else {}),
            **({"perturb": dict(plant.perturb)} if plant.perturb else {}),
        }
    if plant is not None and plant.markers is not None and feedback == "markers" and plant.markers != MarkerNoise():
        record.setdefault("plant", {"name": plant.name})["markers"] = plant.markers.model_dump(mode="json")
    if feedback != "full":
        record["feedback"] = feedback
    if joint_feedback:
        record["joint_feedback"] = joint_feedback
    if hand_params is not None:
        record["hand_params"] = str(Path(hand_params).expanduser().resolve())
    if ball_offset is not None:
        record["ball_offset"] = ball_offset if isinstance(ball_offset, str) else [float(v) for v in ball_offset]
    return record


def environment_options(record: dict[str, Any]) -> dict[str, Any]:
    """RunSpec keyword arguments from an `environment_record`."""
    keys = ("feedback", "joint_feedback", "hand_params", "ball_offset")
    options: dict[str, Any] = {k: record[k] for k in keys if k in record}
    if "plant" in record:
        plant = dict(record["plant"])
        if plant.get("markers") is not None:
            plant["markers"] = MarkerNoise(**plant["markers"])
        options["plant"] = PlantSpec(**plant)
    return options
