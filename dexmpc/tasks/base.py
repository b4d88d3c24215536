"""What every task provides to the closed loop."""

from __future__ import annotations

import functools
import math
import tomllib
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import mujoco
import numpy as np

from dexmpc.cost.objective import Objective
from dexmpc.cost.residuals import Targets
from dexmpc.cost.weights import TERM_NAMES, ConfigError, CostConfig, Weights
from dexmpc.models.p0_params import ACTUATOR_NAMES
from dexmpc.models.scene import FLOOR_DEPTH, Scene
from dexmpc.planners.registry import planner_config
from dexmpc.planners.sampling import SamplingConfig, check_lookahead

# A relaxed cupped hand that cradles the ball on a palm tilted fingertips-down (rad, per actuator).
HOLD_POSE = np.array([1.2, 0.0, 0.3, 0.4, 0.6, 0.4, 0.6, 0.4, 0.6, 0.4, 0.6])
FLAT_POSE = np.zeros(len(ACTUATOR_NAMES))
DEFAULTS_DIR = Path(__file__).with_name("defaults")  # the shipped tasks' <name>.toml files


class TaskError(ValueError):
    """Bad task name or option; the message is one line for the user."""


@dataclass
class EpisodeLog:
    """The plant at every control step, plus the chosen plan's per-term costs."""

    times: list[float] = field(default_factory=list)
    sensordata: list[np.ndarray] = field(default_factory=list)
    term_costs: list[dict[str, float]] = field(default_factory=list)
    drop_times: list[float] = field(default_factory=list)
    drops: list[dict] = field(default_factory=list)  # one Task.drop_event per drop, as drop_times
    frames: list[np.ndarray] = field(default_factory=list)  # rendered frames, when asked for

    def add_drop(self, event: dict) -> None:
        """A drop (a Task.drop_event) counted at its time."""
        self.drop_times.append(float(event["time_s"]))
        self.drops.append(event)

    def array(self) -> np.ndarray:
        return np.asarray(self.sensordata)


@dataclass(frozen=True)
class EvalEpisode:
    """One episode `dexmpc eval` runs for a task: its name and the task options it runs with."""

    name: str
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class PaperRow:
    """The paper's results for a task (a row of its Table III), in its words."""

    label: str
    optimal: str = "-"  # simulation, exhaustive-search weights
    evol: str = "-"  # simulation, evolutionary (VLM) weights
    real: str = "-"  # the real hand


@dataclass(frozen=True)
class AdaptGoal:
    """What the offline (non-VLM) proposer of `dexmpc adapt` aims at for a task: `rule` names one
    of its diagnoses (dexmpc.vlm.providers: "rotate": speed against `target` rad/s and drops;
    "flip": flip height against `target` m, flips and drops)."""

    rule: str
    target: float


class Task(ABC):
    """A task: the plant's goal, its defaults (TOML data) and what the rest of dexmpc reads of it.

    Declarations read by eval, search, adapt and the CLI (a new task sets those that apply):
    `defaults_file` (weights, norms, planner, targets, real time's lookahead, the paper's weights
    and Table III row), `tunable_terms`, `metric_names`, `score` with `score_formula` and
    `score_metrics`, `eval_episodes`, `until_done_text`, `metrics_text`, `plot_series`,
    `description`, `prompt_notes` and `adapt_goal`.
    """

    name: str = ""
    # The TOML of the task's defaults (see DEFAULTS_DIR/*.toml); a subclass's file is merged over
    # its parent task's, so it states only what differs. None: no data of its own.
    defaults_file: ClassVar[Path | None] = None
    planner_defaults: SamplingConfig = planner_config({})  # set from defaults_file (default: Predictive Sampling)
    default_cost: CostConfig = CostConfig()  # set from defaults_file
    scene_overrides: ClassVar[dict] = {}  # SceneOptions fields this task needs (e.g. an arm)
    handles_drops: bool = True  # the loop re-places a dropped ball; a task may manage it itself
    # its episodes need a simulated scenario (catching's throws): not run on a physical hand
    needs_scenario: ClassVar[bool] = False
    # what a user may ask the simulation scenario to do now (the GUI's buttons): see scenario_action
    scenario_actions: ClassVar[tuple[str, ...]] = ()
    drop_distance: float | None = 0.12  # m; None for tasks whose ball flies (it may be far, not lost)
    # the task's fixed targets, copied into each instance's Targets (an episode may retarget its own);
    # set from the [targets] table of defaults_file
    flat_pose: ClassVar[np.ndarray] = FLAT_POSE  # Flat Hand's pose
    hold_pose: ClassVar[np.ndarray] = HOLD_POSE  # the hand's starting pose and Hold Ball's target
    in_hand_point: ClassVar[np.ndarray] = np.zeros(3)  # In Hand's point, from the palm's optimal point
    # in real time, plan from the estimate predicted this far ahead ("auto" or seconds) unless the run
    # says otherwise; None: from the estimate itself. Set from the [realtime] table of defaults_file
    realtime_lookahead: ClassVar[float | str | None] = None
    # how much the ball's position, orientation, velocity and spin count, against a joint's 1, when a
    # plan library (planners/library.py) recorded on this task looks up the nearest states; set
    # from the [library] table of defaults_file (missing parts: 1)
    library_key: ClassVar[dict[str, float]] = {}

    # the cost terms this task uses: the weights search spaces and proposers may set (the arm's and
    # Landing, whose ball never flies off its own accord, only where a task says so)
    tunable_terms: ClassVar[tuple[str, ...]] = tuple(t for t in TERM_NAMES if t not in ("panda_actuator", "landing"))
    metric_names: ClassVar[tuple[str, ...]] = ()  # the keys `metrics` returns
    score_formula: ClassVar[str | None] = None  # `score` as text, for reports and prompts; None: unscored
    score_metrics: ClassVar[tuple[str, ...]] = ()  # the metrics `score` reads
    description: ClassVar[str | None] = None  # the task in words, for a VLM (the paper's Sec. III-C)
    prompt_notes: ClassVar[str] = "generic.md"  # notes for the VLM, in dexmpc/vlm/prompts/tasks/
    adapt_goal: ClassVar[AdaptGoal | None] = None  # None: the offline proposer searches at random
    option_choices: ClassVar[dict[str, tuple]] = {}  # per option with its own defaults, its values

    def __init_subclass__(cls, **kwargs: object) -> None:
        super().__init_subclass__(**kwargs)
        if "defaults_file" not in cls.__dict__:
            return
        data = cls.defaults_data()
        cls.default_cost = _cost(data, f"{cls.name} defaults")
        cls.planner_defaults = _planner(data.get("planner", {}), f"{cls.name} defaults")
        targets = data.get("targets", {})
        what = f"{cls.name} defaults [targets]"
        if "flat_pose" in targets:
            cls.flat_pose = _pose(targets["flat_pose"], f"{what} flat_pose")
        if "hold_pose" in targets:
            cls.hold_pose = _pose(targets["hold_pose"], f"{what} hold_pose")
        if "in_hand_point" in targets:
            cls.in_hand_point = _point(targets["in_hand_point"], f"{what} in_hand_point")
        if "lookahead" in data.get("realtime", {}):
            cls.realtime_lookahead = _lookahead(data["realtime"]["lookahead"], f"{cls.name} defaults [realtime]")
        if "library" in data:
            cls.library_key = _library_key(data["library"], f"{cls.name} defaults [library]")

    def __init__(
        self,
        scene: Scene,
        cost: CostConfig | None = None,
        in_hand_point: Sequence[float] | str | None = None,
        hold_pose: Mapping[str, float] | None = None,
    ) -> None:
        self.scene = scene
        self.cost = cost or self.default_cost
        pose = self.hold_pose if hold_pose is None else _pose_with(self.hold_pose, hold_pose)
        if in_hand_point is None:
            point = self.in_hand_point
        elif isinstance(in_hand_point, str):
            if in_hand_point != SETTLED:
                raise TaskError(f"in_hand_point must be three numbers in metres or {SETTLED!r} (got {in_hand_point!r})")
            point = settled_point(scene, np.concatenate([pose, scene.arm_home]))
        else:
            point = _point(in_hand_point, "in_hand_point")
        self.targets = Targets(hold_pose=pose.copy(), flat_pose=self.flat_pose.copy(), in_hand_point=point.copy())
        self.objective = Objective(scene, self.cost, self.targets)

    def set_cost(self, cost: CostConfig) -> None:
        """New weights (and norms) for the planner from its next iteration on (the GUI's sliders)."""
        self.cost = cost
        self.objective.set_cost(cost)

    @classmethod
    def defaults_data(cls) -> dict:
        """The task's defaults as one table: its defaults_file merged over its parent task's."""
        return _defaults_data(cls)

    @classmethod
    def defaults_for(cls, **options: object) -> tuple[CostConfig, SamplingConfig]:
        """The default cost and planner settings for these task options (a task may tune them per
        option, e.g. rolling per axis, with `option_defaults`). A weights file is merged over this cost."""
        return cls.default_cost, cls.planner_defaults

    @classmethod
    def option_defaults(cls, option: str, value: str) -> tuple[CostConfig, SamplingConfig]:
        """The defaults with the data's [<option>."<value>"] table (weights, planner) merged over them."""
        return _option_defaults(cls, option, value)

    @classmethod
    def target_default(cls, name: str) -> object:
        """A value of the data's [targets] table (e.g. target_height); None when it has none."""
        return cls.defaults_data().get("targets", {}).get(name)

    @classmethod
    def paper_weights(cls) -> Weights | None:
        """The paper's weights for this task (the data's [paper.weights]); None when it gave none."""
        table = cls.defaults_data().get("paper", {}).get("weights")
        return None if table is None else Weights.model_validate(table)

    @classmethod
    def paper_row(cls) -> PaperRow | None:
        """The paper's Table III row for this task (the data's [paper.table]); None when it has none."""
        table = cls.defaults_data().get("paper", {}).get("table")
        return None if table is None else PaperRow(**table)

    @classmethod
    def paper_episode_row(cls, episode: str) -> PaperRow | None:
        """The paper's result for one of the task's eval episodes (e.g. one rolling axis), if it gives one."""
        table = cls.defaults_data().get("paper", {}).get("episodes", {}).get(episode)
        return None if table is None else PaperRow(label=episode, **table)

    @classmethod
    def eval_episodes(cls, eval_options: Mapping[str, object]) -> list[EvalEpisode]:
        """The episodes `dexmpc eval` runs for this task (eval_options: the eval's settings, such as
        {"throws": 100}). Default: one episode named after the task, with its default options."""
        return [EvalEpisode(cls.name)]

    @classmethod
    def until_done_text(cls, eval_options: Mapping[str, object]) -> str | None:
        """None: an eval without --duration runs this task for the eval's default duration.
        Otherwise it runs until the task stops itself, and this says when, in words."""
        return None

    @classmethod
    def score(cls, metrics: Mapping[str, object]) -> float:
        """The task score of an episode's metrics (higher is better), as `score_formula` says;
        ConfigError when a metric it needs is missing."""
        raise ConfigError(f"task {cls.name!r} has no score")

    @classmethod
    def metrics_text(cls, metrics: Mapping[str, float]) -> str:
        """The metrics in the paper's wording (for the eval table)."""
        return ", ".join(f"{k}={v:.4g}" for k, v in metrics.items() if isinstance(v, int | float))

    @classmethod
    def plot_series(cls, sensor: object, data: np.ndarray, task_options: Mapping[str, object]) -> dict:
        """What this task adds to an episode's plots, from its sensor log `data` (``sensor(data, name)``
        reads one sensor, as Scene.sensor does): "ball_height" with "target_height" (a height plot),
        or "angular_velocity" about "axis" with "desired_speed" (a rotation plot). Default: nothing."""
        return {}

    def initial_ctrl(self) -> np.ndarray:
        """Hand in the task's hold pose; an arm (if any) at its home pose."""
        ctrl = np.concatenate([self.targets.hold_pose, self.scene.arm_home])
        return np.clip(ctrl, self.scene.ctrl_low, self.scene.ctrl_high)

    def update_targets(self, sensordata: np.ndarray, time: float) -> None:  # noqa: B027 (optional hook)
        """Called once per control step with the plant's sensors, before planning."""

    def on_reset(self, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> None:  # noqa: B027 (optional hook)
        """The simulation scenario: called once after a simulated plant is reset, before the first
        control step, with the plant's scene and data (a twin's layout is not the planner's)."""

    def after_control_step(self, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> str:
        """The simulation scenario: called after each control period of a simulated plant's motion
        (its scene and data). Return "continue", "reset" (the task re-posed the plant: restart
        the planner from the hand's initial commands) or "stop"."""
        return "continue"

    def scenario_action(self, name: str, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> str:
        """The simulation scenario's action `name` (one of `scenario_actions`) now, on a simulated
        plant's scene and data; returns as after_control_step does. TaskError for another name."""
        offered = ", ".join(self.scenario_actions) or "none"
        raise TaskError(f"{self.name} has no scenario action {name!r} (it has: {offered})")

    def floor_height(self, ball_radius: float, scene: Scene | None = None) -> float:
        """World z below which the ball counts as on the floor (of `scene`, default the planner's)."""
        return float(getattr(scene or self.scene, "floor_z", -FLOOR_DEPTH)) + ball_radius + 0.005

    def drop_reason(self, sensordata: np.ndarray, scene: Scene | None = None) -> str | None:
        """Why the ball has left the hand, None while it has not: "below the palm" (more than a
        radius below the palm plane at its resting point: it fell past an edge), "on the floor",
        or (when the task sets `drop_distance`) "far from the palm" (farther than that from the
        palm's optimal point). `scene`: whose layout `sensordata` has (default: the planner's)."""
        scene = scene or self.scene
        r = scene.options.ball_radius
        rel = scene.sensor(sensordata, "ball_pos")
        if scene.sensor(sensordata, "ball_world_pos")[2] < self.floor_height(r, scene):
            return "on the floor"
        if rel[2] < -r:
            return "below the palm"
        if self.drop_distance is not None and np.linalg.norm(rel) > self.drop_distance:
            return "far from the palm"
        return None

    def is_dropped(self, sensordata: np.ndarray, scene: Scene | None = None) -> bool:
        """The ball has left the hand (`drop_reason` says why)."""
        return self.drop_reason(sensordata, scene) is not None

    def drop_event(self, sensordata: np.ndarray, time: float, scene: Scene | None = None) -> dict | None:
        """The drop at `time`, None when the ball is still in the hand: why (`drop_reason`), over
        which edge of the palm it left (the larger of its hand-frame x and y offsets from the
        optimal point: "fingertips" +x, "wrist" -x, "pinky side" +y, "thumb side" -y), where it
        was and how fast it moved (hand frame, m and m/s)."""
        scene = scene or self.scene
        reason = self.drop_reason(sensordata, scene)
        if reason is None:
            return None
        rel = scene.sensor(sensordata, "ball_pos")
        x, y = rel[0], rel[1]
        edge = ("fingertips" if x >= 0 else "wrist") if abs(x) >= abs(y) else ("pinky side" if y >= 0 else "thumb side")
        return {
            "time_s": float(time),
            "reason": reason,
            "edge": edge,
            "ball_pos_m": [float(v) for v in rel],
            "ball_velocity_m_s": [float(v) for v in scene.sensor(sensordata, "ball_linvel")],
        }

    @abstractmethod
    def metrics(self, log: EpisodeLog, duration: float) -> dict[str, float]:
        """The task's metrics from a finished episode."""

    def events(self) -> list[dict]:
        """The episode's scored events so far, one JSON-serialisable dict each (catching: one per
        throw, with its outcome and why), for the run JSON's "events". Default: none."""
        return []

    def describe(self) -> dict:
        """Task options for the JSON config block (a task adds its own to these)."""
        return {"in_hand_point_m": self.targets.in_hand_point.tolist(), "hold_pose": self.targets.hold_pose.tolist()}


def metric_value(metrics: Mapping[str, object], key: str, *, missing_zero: bool = False) -> float:
    """A finite metric as a float; ConfigError (one line) when missing or not a number, unless
    `missing_zero` (then 0.0)."""
    value = metrics.get(key)
    if value is None and missing_zero:
        return 0.0
    if value is None:
        raise ConfigError(f"metric {key!r} missing (have: {', '.join(sorted(metrics)) or 'none'})")
    try:
        value = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"metric {key!r} is not a number: {value!r}") from None
    if not math.isfinite(value):
        if missing_zero:
            return 0.0
        raise ConfigError(f"metric {key!r} is not finite: {value}")
    return value


def format_number(value: object, digits: int) -> str:
    """`value` with `digits` decimals; "-" when it is not a finite number."""
    if not isinstance(value, int | float) or not math.isfinite(value):
        return "-"
    return f"{value:.{digits}f}"


@functools.cache
def read_defaults(path: Path) -> dict:
    """A task defaults TOML file (read once)."""
    with open(path, "rb") as f:
        return tomllib.load(f)


def _merged(base: dict, over: Mapping) -> dict:
    """`over` merged into a copy of `base`, table by table."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), dict) else value
    return out


@functools.cache
def _defaults_data(cls: type[Task]) -> dict:
    data: dict = {}
    for klass in reversed(cls.__mro__):
        path = klass.__dict__.get("defaults_file")
        if path is not None:
            data = _merged(data, read_defaults(Path(path)))
    return data


def _cost(table: Mapping, what: str) -> CostConfig:
    try:
        return CostConfig.model_validate({"weights": table.get("weights", {}), "norms": table.get("norms", {})})
    except ValueError as exc:
        raise ConfigError(f"{what}: {exc}") from None


def _planner(table: Mapping, what: str, base: SamplingConfig | None = None) -> SamplingConfig:
    """A [planner] table (`name`, default ps, and its parameters) over `base`."""
    table = dict(table)
    shared = table.get("shared_noise_actuators")
    if shared is not None:  # actuator names in the data
        table["shared_noise_actuators"] = tuple(ACTUATOR_NAMES.index(n) for n in shared)
    try:
        return planner_config(table, base)
    except ValueError as exc:
        raise ConfigError(f"{what}: {exc}") from None


@functools.cache
def _option_defaults(cls: type[Task], option: str, value: str) -> tuple[CostConfig, SamplingConfig]:
    data = cls.defaults_data()
    table = data.get(option, {}).get(value, {})
    what = f"{cls.name} defaults [{option}.{value!r}]"
    cost = _cost(_merged(data, {"weights": table.get("weights", {})}), what)
    planner = _planner(table.get("planner", {}), what, base=cls.planner_defaults)
    return cost, planner


LIBRARY_KEY_PARTS = ("ball_position", "ball_orientation", "ball_velocity", "ball_spin")


def _library_key(table: object, what: str) -> dict[str, float]:
    if not isinstance(table, dict) or any(k not in LIBRARY_KEY_PARTS for k in table):
        raise TaskError(f"{what}: a table of {', '.join(LIBRARY_KEY_PARTS)}")
    out = {}
    for key, value in table.items():
        if isinstance(value, bool) or not isinstance(value, int | float) or not (0 <= value < math.inf):
            raise TaskError(f"{what} {key}: a finite number >= 0 (got {value!r})")
        out[key] = float(value)
    return out


def _lookahead(value: object, what: str) -> float | str:
    """A default real-time lookahead: "auto" or seconds (`check_lookahead`); TaskError in one line otherwise."""
    try:
        return check_lookahead(value)
    except ValueError as exc:
        raise TaskError(f"{what}: {exc}") from None


def _pose(value: Sequence[float], what: str) -> np.ndarray:
    """One finite angle (rad) per hand actuator; TaskError in one line otherwise."""
    try:
        pose = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        pose = None
    if pose is None or pose.shape != (len(ACTUATOR_NAMES),) or not np.all(np.isfinite(pose)):
        raise TaskError(f"{what} must be {len(ACTUATOR_NAMES)} finite angles in rad, one per actuator (got {value!r})")
    return pose


def _pose_with(pose: np.ndarray, changes: Mapping[str, float]) -> np.ndarray:
    """`pose` with the named actuators' angles changed (hold_pose={"thumb_cmc": 0.6}); TaskError in
    one line for an unknown actuator or an angle that is not a finite number."""
    if not isinstance(changes, Mapping):
        raise TaskError(f"hold_pose must map actuator names to angles in rad (got {changes!r})")
    out = pose.copy()
    for name, angle in changes.items():
        if name not in ACTUATOR_NAMES:
            raise TaskError(f"hold_pose: unknown actuator {name!r}; choose from {', '.join(ACTUATOR_NAMES)}")
        try:
            value = float(angle)
        except (TypeError, ValueError):
            value = math.nan
        if not math.isfinite(value):
            raise TaskError(f"hold_pose: {name} must be a finite angle in rad (got {angle!r})")
        out[ACTUATOR_NAMES.index(name)] = value
    return out


SETTLED = "settled"  # In Hand's point where the ball comes to rest on the planner's own hand
SETTLE_S = 3.0  # how long `settled_point` lets the ball roll on the held hand


def settled_point(scene: Scene, ctrl: np.ndarray, seconds: float = SETTLE_S) -> np.ndarray:
    """Where the ball comes to rest on `scene`'s hand held at `ctrl` (hand, then arm): its
    `ball_pos` (hand frame, from the palm's optimal point) `seconds` after a reset. On a palm that
    a calibration sloped, the ball rolls off the optimal point into the fingers; an In Hand target
    there asks the planner to roll it where it lies rather than hold it up the slope."""
    data = mujoco.MjData(scene.model)
    scene.reset(data)
    scene.set_hand_pose(data, np.clip(ctrl, scene.ctrl_low, scene.ctrl_high))  # and commands it
    mujoco.mj_forward(scene.model, data)
    for _ in range(round(seconds / scene.model.opt.timestep)):
        mujoco.mj_step(scene.model, data)
    mujoco.mj_forward(scene.model, data)
    point = scene.sensor(data.sensordata, "ball_pos").copy()
    if not np.all(np.isfinite(point)):
        raise TaskError("the ball does not come to rest on this hand (in_hand_point = 'settled')")
    return point


def _point(value: Sequence[float], what: str) -> np.ndarray:
    """Three finite metres (a hand-frame offset); TaskError in one line otherwise."""
    try:
        point = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise TaskError(f"{what} must be three numbers in metres (got {value!r})") from None
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        raise TaskError(f"{what} must be three finite numbers in metres (got {value!r})")
    return point
