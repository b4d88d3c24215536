"""`dexmpc eval`: every task with its default (or given) weights, side by side with the paper.

`plan_episodes` turns the task list into episodes, as each task declares (`Task.eval_episodes`:
rolling one per axis, named ``rolling_+x`` ... ``rolling_-z``; by default one named after the
task). `run_episodes` runs them in worker processes (a `dexmpc.runtime.pool.WorkerPool`; each
episode single-threaded, nthread=1) and keeps going when one fails. `write_outputs` writes, into
the output folder:

* ``results.json``: {episode name: the object ``dexmpc run --json`` writes}; a failed episode maps
  to {"task", "episode", "error"}; an unfinished one (Ctrl-C) is left out;
* ``eval.json``: the settings, the machine (CPU count, processor, load average at the start and
  the end) and each episode's status, wall time and real-time factor;
* ``results.md``: a table shaped like the paper's Table III, our numbers beside the paper's, then
  the episodes' timing and the machine;
* ``summary.json`` (with more than one seed; episodes then named ``NAME@sSEED``): per episode, each
  metric's mean over the seeds, 95 % interval, n and per-seed values (`dexmpc.runtime.over_seeds`),
  also a section of results.md;
* PNG plots: ``ball_height_<episode>.png`` (flipping tasks), ``rotation_rolling.png`` (all rolling
  axes) and ``cost_terms_<episode>.png`` (every finished episode).
"""

from __future__ import annotations

import os
import time as wallclock
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from dexmpc.cost.weights import ConfigError, load_cost_config
from dexmpc.media.plots import plot_ball_height, plot_rotation, plot_term_costs, rotation_angle, term_cost_series
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.planners.rollout_backend import rollout_threads
from dexmpc.runtime.bench import machine_info as bench_machine_info
from dexmpc.runtime.closed_loop import CONTROL_HZ
from dexmpc.runtime.episode import file_planner, planner_settings, run_task
from dexmpc.runtime.eval_resume import SERIES_DIR
from dexmpc.runtime.outputs import check_output_path, write_json, write_text_atomic
from dexmpc.runtime.over_seeds import SEED_SEPARATOR, seeded_name, summarize, summary_markdown
from dexmpc.runtime.pool import WorkerPool
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.base import PaperRow, Task, TaskError
from dexmpc.tasks.base import format_number as _num
from dexmpc.tasks.flip_metrics import LEAVE_HEIGHT
from dexmpc.tasks.registry import get_task_class, registered_tasks
from dexmpc.text import one_line

EVAL_TASKS: tuple[str, ...] = tuple(registered_tasks())
DEFAULT_EVAL_DURATION_S = 600.0

DoneCallback = Callable[[str, dict, int, int], None]  # (episode name, its entry, finished, total)
EpisodeFn = Callable[["EpisodeSpec"], dict]  # runs in a worker: {"result": ..., "series": ...}


# --- what to run ----------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeSpec:
    name: str
    task: str
    duration: float | None  # None: the task's max_duration (catching: until all throws are done)
    seed: int = 0
    axis: str | None = None
    weights_path: str | None = None
    task_options: dict = field(default_factory=dict)
    # RunSpec's plant, feedback and joint_feedback (empty: the planner's own model, full state)
    plant_options: dict = field(default_factory=dict)
    planner: dict = field(default_factory=dict)  # RunSpec's planner settings (empty: the task's)
    realtime: bool = False  # RunSpec's: the planner on the wall clock, on all cores (one episode at a time)


def parse_tasks(text: str) -> list[str]:
    """``"rolling, flipping"`` -> ["rolling", "flipping"]: registered names, duplicates dropped;
    TaskError (one line, listing the valid names) for an unknown one."""
    names: list[str] = []
    for part in text.split(","):
        name = part.strip()
        if name and name not in names:
            get_task_class(name)
            names.append(name)
    if not names:
        raise TaskError(f"no task given; choose from {', '.join(registered_tasks())}")
    return names


def parse_weights(items: Iterable[str]) -> dict[str, str]:
    """``["rolling=w.toml", ...]`` -> {"rolling": "w.toml"}; ConfigError for a malformed item."""
    out: dict[str, str] = {}
    for item in items:
        task, sep, path = item.partition("=")
        task, path = task.strip(), path.strip()
        if not sep or not task or not path:
            raise ConfigError(f"--weights expects TASK=FILE (got {item!r})")
        if task in out:
            raise ConfigError(f"--weights given twice for task {task!r}")
        out[task] = path
    return out


def plan_episodes(
    tasks: Sequence[str],
    *,
    duration: float | None = None,
    seed: int = 0,
    weights: Mapping[str, str] | None = None,
    throws: int = 100,
    plant_options: Mapping[str, object] | None = None,
    planner: Mapping[str, object] | None = None,
    realtime: bool = False,
) -> list[EpisodeSpec]:
    """The episodes for `tasks`, as each task's `eval_episodes` declares. duration None:
    DEFAULT_EVAL_DURATION_S, or, for a task with an `until_done_text` (catching), until it stops
    itself (catching: after its `throws` throws). `planner`: every episode's planner settings over
    its task's (`name`: ps, mppi, cem, at the task's shared settings, and parameters; None: the
    task's). Weights files (and their [planner] tables), the planner settings and each episode's
    run (`episode_run_spec`) are checked here, against every task, so a bad one fails before any run."""
    weights = dict(weights or {})
    for task in tasks:
        get_task_class(task)
    unknown = sorted(set(weights) - set(tasks))
    if unknown:
        raise ConfigError(
            f"--weights names task(s) {', '.join(unknown)} that are not evaluated (tasks: {', '.join(tasks)})"
        )
    resolved: dict[str, str] = {}
    for task in tasks:
        cls = get_task_class(task)
        path = weights.get(task)
        if path is None and not planner:
            continue
        model = build_scene(SceneOptions(**cls.scene_overrides)).model
        if path is not None:
            load_cost_config(path, cls.default_cost)  # ConfigError with the reason
            resolved[task] = str(Path(path).expanduser().resolve())
        planner_settings(file_planner(path, cls.planner_defaults, model), dict(planner or {}), model)
    eval_options = {"throws": int(throws)}
    specs: list[EpisodeSpec] = []
    for task in tasks:
        cls = get_task_class(task)
        default = None if cls.until_done_text(eval_options) else DEFAULT_EVAL_DURATION_S
        for episode in cls.eval_episodes(eval_options):
            options = dict(episode.options)
            axis = options.pop("axis", None)  # run_task's own parameter
            specs.append(
                EpisodeSpec(
                    episode.name,
                    task,
                    duration or default,
                    seed=int(seed),
                    axis=axis,
                    weights_path=resolved.get(task),
                    task_options=options,
                    plant_options=dict(plant_options or {}),
                    planner=dict(planner or {}),
                    realtime=realtime,
                )
            )
    for spec in specs:  # RunSpec's checks (flags that do not go together) here, not in every worker
        episode_run_spec(spec)
    return specs


def plan_seeded_episodes(tasks: Sequence[str], seeds: Sequence[int], **options) -> list[EpisodeSpec]:
    """`plan_episodes` for every seed. One seed: exactly its episodes, names unchanged; several: each
    episode once per seed, named NAME@sSEED (``rolling_+x@s1``), an episode's seeds side by side."""
    base = plan_episodes(tasks, seed=seeds[0], **options)
    if len(seeds) == 1:
        return base
    return [replace(spec, name=seeded_name(spec.name, seed), seed=seed) for spec in base for seed in seeds]


# --- one episode, in a worker ---------------------------------------------------------------


def episode_series(task: str, result: dict, log) -> dict:
    """What the plots need from an episode's log, as arrays: times, drop times, the per-term
    costs that are ever non-zero, and the ball's height (flipping tasks) or its rotation angle
    about the target axis (rolling)."""
    cls = get_task_class(task)
    times = np.asarray(log.times, dtype=float)
    series: dict = {
        "times": times,
        "drop_times": [float(t) for t in log.drop_times],
        "terms": term_cost_series(log.term_costs),
    }
    if not len(times) or cls.plot_series.__func__ is Task.plot_series.__func__:  # nothing task-specific
        return series
    scene = build_scene(SceneOptions(**cls.scene_overrides))  # the same sensor layout as the run's
    series.update(cls.plot_series(scene.sensor, log.array(), result["config"]["task_options"]))
    if "angular_velocity" in series:
        series["rotation_angle"] = rotation_angle(times, series.pop("angular_velocity"))
    return series


def episode_run_spec(spec: EpisodeSpec) -> RunSpec:
    """The run of one episode (lock-step: single-threaded; real time: on all cores); constructing
    it validates it (ConfigError, one line)."""
    return RunSpec(
        spec.task,
        axis=spec.axis,
        duration=spec.duration,
        seed=spec.seed,
        weights_path=spec.weights_path,
        realtime=spec.realtime,
        nthread=None if spec.realtime else 1,
        task_options=spec.task_options,
        planner=spec.planner,
        **spec.plant_options,
    )


def run_episode(spec: EpisodeSpec) -> dict:
    """Run one episode (single-threaded); {"result": the `run --json` object, "series": plot data}."""
    result, log = run_task(episode_run_spec(spec))
    return {"result": result, "series": episode_series(spec.task, result, log)}


# --- many episodes, in parallel ---------------------------------------------------------------


@dataclass
class EvalOutcome:
    specs: list[EpisodeSpec]
    results: dict[str, dict] = field(default_factory=dict)  # name -> run result or failure
    series: dict[str, dict] = field(default_factory=dict)  # name -> plot data (finished ones)
    interrupted: bool = False
    wall_time_s: float = 0.0

    @property
    def not_finished(self) -> list[str]:
        return [s.name for s in self.specs if s.name not in self.results]

    def failed(self) -> list[str]:
        return [name for name, r in self.results.items() if "error" in r]


def _error_text(exc: BaseException) -> str:
    """A failed episode's reason (in its worker): ``Type: message``, one line."""
    return f"{type(exc).__name__}: {one_line(exc) or 'no message'}"[:500]


def _failure(spec: EpisodeSpec, error: str) -> dict:
    return {"task": spec.task, "episode": spec.name, "error": error}


def run_episodes(
    specs: Sequence[EpisodeSpec],
    workers: int | None = None,
    on_done: DoneCallback | None = None,
    episode_fn: EpisodeFn | None = None,
    finished: tuple[Mapping[str, dict], Mapping[str, dict]] | None = None,
    checkpoint: Callable[[EvalOutcome, str], None] | None = None,
) -> EvalOutcome:
    """Run every episode, `workers` at a time (default: CPU count), each in a worker process of a
    `WorkerPool`. A failing episode, or one whose worker dies, is recorded with its error and the
    others go on; on Ctrl-C the running ones are stopped and the outcome (``interrupted`` True)
    holds the finished ones. episode_fn: a picklable module-level stand-in for `run_episode` (tests).
    finished: (results, plot data) of episodes already run (a resumed evaluation), kept, not run.
    checkpoint: called with the outcome so far and the episode's name after each one finishes."""
    episode_fn = episode_fn or run_episode
    workers = max(1, int(workers or os.cpu_count() or 1))
    outcome = EvalOutcome(list(specs))
    if finished is not None:
        outcome.results.update(finished[0])
        outcome.series.update(finished[1])
    start = wallclock.perf_counter()
    queue = [(key, spec) for key, spec in enumerate(specs) if spec.name not in outcome.results]
    pool: WorkerPool | None = None
    try:
        if queue:  # a resumed evaluation may have nothing left to run
            pool = WorkerPool(episode_fn, min(workers, len(queue)), describe=_error_text)
        for done in pool.outcomes(queue) if pool is not None else []:
            spec = specs[done.key]
            if done.ok:
                entry = done.result["result"]
                outcome.series[spec.name] = done.result["series"]
            elif done.crash:
                entry = _failure(spec, f"RuntimeError: the worker process died ({done.crash})")
            else:
                entry = _failure(spec, done.error or "no message")
            outcome.results[spec.name] = entry
            if checkpoint is not None:
                checkpoint(outcome, spec.name)
            if on_done is not None:
                on_done(spec.name, entry, len(outcome.results), len(outcome.specs))
    except KeyboardInterrupt:
        outcome.interrupted = True
    finally:
        if pool is not None:
            pool.shutdown()  # kills the workers still running (Ctrl-C)
    outcome.wall_time_s = wallclock.perf_counter() - start
    return outcome


# --- outputs ----------------------------------------------------------------------------------


def machine_info(realtime: bool = False) -> dict:
    info = bench_machine_info(rollout_threads(None if realtime else 1))  # real time: the backend's default
    info["nthread_per_episode"] = info.pop("nthread")
    return info


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def summary_cell(entry: Mapping | None) -> str:
    if entry is None:
        return "not finished"
    if "error" in entry:
        return "failed: " + one_line(entry["error"])[:120].replace("|", "/")
    return _metrics_text(entry.get("task", ""), entry.get("metrics") or {}) + (
        " (interrupted)" if entry.get("interrupted") else ""
    )


def _metrics_text(task: str, metrics: Mapping[str, float]) -> str:
    """Our metrics in the paper's wording, as the task words them."""
    try:
        return get_task_class(task).metrics_text(metrics)
    except TaskError:  # not a registered task: the generic wording
        return ", ".join(f"{k}={v:.4g}" for k, v in metrics.items() if isinstance(v, int | float))


def _mean_summary(task: str, entries: list[dict], total: int) -> str:
    """The mean of a task's episodes' metrics (e.g. over rolling's axes), in the task's wording."""
    from dexmpc.tuning.score import average_metrics

    ok = [e for e in entries if "error" not in e and e.get("metrics")]
    if not ok:
        return "failed" if entries else "not finished"
    mean = {k: v for k, v in average_metrics([e["metrics"] for e in ok]).items() if v is not None}
    return f"{_metrics_text(task, mean)} (mean of {len(ok)}/{total} episodes)"


def _paper_row(task: str) -> PaperRow:
    try:
        row = get_task_class(task).paper_row()
    except TaskError:
        row = None
    return row or PaperRow(label=task)


def _seeds_text(settings: Mapping) -> str:
    seeds = settings.get("seeds") or [settings.get("seed")]
    return f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {', '.join(map(str, seeds))} (episode NAME@sSEED)"


def _plant_text(plant: Mapping | None) -> str:
    """The eval's plant and feedback in words (none recorded: the planner's own model, full state)."""
    plant = plant or {"name": "sim", "feedback": "full"}
    name = plant.get("name", "sim")
    where = {
        "sim": "plant: the planner's own model",
        "official": f"plant: the authors' MJCF ({plant.get('model_path')})",
        "perturbed": "plant: our model perturbed ("
        + ", ".join(f"{k} x{v:g}" for k, v in (plant.get("perturb") or {}).items())
        + ")",
    }.get(name, f"plant: {name}")
    sensing = {
        "full": "full-state feedback",
        "markers": "the paper's sensing (ball position from markers into the planner's simulation"
        + {True: ", the plant's joint angles", "ekf": ", joint angles by an EKF on the plant's tendon lengths"}.get(
            plant.get("joint_feedback"), ", no joint feedback"
        )
        + ")",
    }.get(plant.get("feedback", "full"), str(plant.get("feedback")))
    return f"{where}, {sensing}"


def _mode_text(settings: Mapping) -> str:
    if settings.get("realtime"):
        return (
            "real-time planning (the planner iterating in a thread on the wall clock, on all cores, one episode "
            "at a time; the iterations it managed per 1/30 s control step are in the Episodes table)"
        )
    return "lock-step planning (each episode's planner iterations per 1/30 s control step are in the Episodes table)"


def _iterations_per_step(entry: Mapping) -> str:
    """Lock-step: the planner's iterations per control step; real time: how many it managed, on average."""
    config = entry.get("config") or {}
    if config.get("mode") != "realtime":
        return str((config.get("planner") or {}).get("iterations", "-"))
    done = (entry.get("timing") or {}).get("planner_iterations")
    steps = round((entry.get("simulated_s") or 0.0) * CONTROL_HZ)
    return f"{done / steps:.2f}" if done is not None and steps else "-"


def results_markdown(outcome: EvalOutcome, settings: Mapping, machine: Mapping, plots: Sequence[str]) -> str:
    names = [s.name for s in outcome.specs]
    tasks = list(dict.fromkeys(s.task for s in outcome.specs))
    header = (
        "| Task | Ours (sim) | Paper sim (optimal weights) | Paper sim (evol. weights) | Paper real (optimal weights) |"
    )
    lines = [
        "# dexmpc eval: results beside the paper's Table III",
        "",
        f"Simulated time per episode: {settings['duration_text']}; {_seeds_text(settings)}; our hand model; "
        f"{_plant_text(settings.get('plant'))}; {_mode_text(settings)}; weights: the tasks' "
        "defaults (as `dexmpc run TASK` without --weights)"
        + "".join(f", {t} from {p}" for t, p in settings["weights"].items())
        + "; each episode's weights are in results.json.",
        "",
        header,
        "|---|---|---|---|---|",
    ]
    with_paper = [t for t in registered_tasks() if get_task_class(t).paper_row() is not None]
    for task in [*with_paper, *[t for t in tasks if t not in with_paper]]:
        row = _paper_row(task)
        label, optimal, evol, real = row.label, row.optimal, row.evol, row.real
        if task not in tasks:
            lines.append(f"| {label} | not run | {optimal} | {evol} | {real} |")
            continue
        specs = [spec for spec in outcome.specs if spec.task == task]
        if len(specs) == 1:
            cell = summary_cell(outcome.results.get(specs[0].name))
            lines.append(f"| {label} | {cell} | {optimal} | {evol} | {real} |")
            continue
        entries = [outcome.results[spec.name] for spec in specs if spec.name in outcome.results]
        lines.append(f"| {label} | {_mean_summary(task, entries, len(specs))} | {optimal} | {evol} | {real} |")
        for spec in specs:
            episode_row = _episode_paper_row(spec) or PaperRow(label=spec.name)
            lines.append(
                f"| &nbsp;&nbsp;{spec.name} | {summary_cell(outcome.results.get(spec.name))} | "
                f"{episode_row.optimal} | {episode_row.evol} | - |"
            )
    lines += [
        "",
        "Paper: Table III; per-axis rolling from Section IV-B-1 (the text gives the evolutionary rolling "
        "result as -omega_x = 0.97 rad/s with 0.6 drops/min, Table III as 0.99 rad/s). The paper's catching "
        "was on the real hand only: 24 of 36 human throws; ours uses the seeded throw distribution of "
        "`dexmpc.tasks.catching.ThrowDistribution`. Flip heights are the mean apex of the counted flips "
        "above the palm's resting point.",
        "",
        "## Episodes",
        "",
        "| Episode | Status | Simulated s | Wall s | Real-time factor | Median plan ms | Iterations per step |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in names:
        entry = outcome.results.get(name)
        if entry is None:
            lines.append(f"| {name} | not finished | - | - | - | - | - |")
        elif "error" in entry:
            error = one_line(entry["error"])[:200].replace("|", "/")
            lines.append(f"| {name} | failed: {error} | - | - | - | - | - |")
        else:
            timing = entry.get("timing") or {}
            iterations = _iterations_per_step(entry)
            lines.append(
                f"| {name} | ok | {_num(entry.get('simulated_s'), 1)} | {_num(timing.get('wall_time_s'), 1)} | "
                f"{_num(timing.get('realtime_factor'), 3)} | {_num(timing.get('median_plan_ms'), 1)} | {iterations} |"
            )
    lines += [
        "",
        "## Machine",
        "",
        f"- processor: {machine.get('processor')}",
        f"- CPUs: {machine.get('cpu_count')} ({machine.get('usable_cpus')} usable); "
        f"{settings['workers']} worker processes, {machine.get('nthread_per_episode')} rollout thread(s) per episode",
        f"- load average (1, 5, 15 min): {machine.get('load_average')} at the start, "
        f"{machine.get('load_average_end')} at the end",
        f"- {machine.get('platform')}; Python {machine.get('python')}; MuJoCo {machine.get('mujoco')}",
        f"- wall time: {settings['wall_time_s']:.1f} s"
        + (
            f" for the episodes run this time; {', '.join(settings['resumed_episodes'])} kept from an earlier run "
            "(`--resume`; their own wall times above)"
            if settings.get("resumed_episodes")
            else ""
        )
        + ("; interrupted (Ctrl-C): unfinished episodes are missing" if outcome.interrupted else ""),
    ]
    if plots:
        lines += ["", "## Plots", "", *[f"- [{p}]({p})" for p in plots]]
    return "\n".join(lines) + "\n"


def seeds_summary(outcome: EvalOutcome) -> dict[str, dict]:
    """Each episode's metrics over its seeds (`over_seeds.summarize`), by episode name without the
    seed suffix."""
    episodes: dict[str, list[tuple[int, dict | None]]] = {}
    for spec in outcome.specs:
        name = spec.name.rpartition(SEED_SEPARATOR)[0] or spec.name
        episodes.setdefault(name, []).append((spec.seed, outcome.results.get(spec.name)))
    return summarize(episodes)


def _episode_paper_row(spec: EpisodeSpec) -> PaperRow | None:
    """The paper's result for this episode (rolling: its axis), whatever its seed; None if none."""
    name = spec.name.rpartition(SEED_SEPARATOR)[0] or spec.name
    try:
        return get_task_class(spec.task).paper_episode_row(name)
    except TaskError:
        return None


def _paper_sim(spec: EpisodeSpec) -> str:
    """The paper's simulation figure for an episode (rolling: its axis), else its task's."""
    row = _episode_paper_row(spec) or _paper_row(spec.task)
    return row.optimal


def _with_seeds_section(markdown: str, outcome: EvalOutcome, summary: Mapping[str, dict], seeds: Sequence[int]) -> str:
    paper = {spec.name.rpartition(SEED_SEPARATOR)[0]: _paper_sim(spec) for spec in outcome.specs}
    section = summary_markdown(summary, seeds, lambda name: paper.get(name, "-"))
    return markdown.replace("\n## Episodes\n", f"\n{section}\n## Episodes\n", 1)


def write_plots(out: Path, outcome: EvalOutcome) -> list[str]:
    """The PNGs for the finished episodes; returns their file names."""
    written: list[str] = []
    rotation: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    desired_speed = None
    for spec in outcome.specs:
        series = outcome.series.get(spec.name)
        if series is None:
            continue
        times = series["times"]
        if "ball_height" in series:
            path = plot_ball_height(
                out / f"ball_height_{spec.name}.png",
                times,
                series["ball_height"],
                title=f"{spec.name}: ball height above the palm",
                target=series.get("target_height"),
                leave_height=LEAVE_HEIGHT,
                drop_times=series["drop_times"],
            )
            written.append(path.name)
        if "rotation_angle" in series:
            rotation[spec.name] = (times, series["rotation_angle"])
            desired_speed = series.get("desired_speed", desired_speed)
        path = plot_term_costs(
            out / f"cost_terms_{spec.name}.png", times, series["terms"], title=f"{spec.name}: cost per term"
        )
        written.append(path.name)
    if rotation:
        path = plot_rotation(
            out / "rotation_rolling.png",
            rotation,
            desired_speed=desired_speed,
            title="rolling: ball rotation about each target axis",
        )
        written.append(path.name)
    return written


def prepare_out(out: str | Path) -> Path:
    """Create the output folder and check it takes files (ConfigError if not), before any episode."""
    out = Path(out).expanduser()
    if out.exists() and not out.is_dir():
        raise ConfigError(f"cannot write results to {out}: it is a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create {out}: {exc.strerror or exc}") from None
    for name in ("results.json", "eval.json", "results.md"):
        check_output_path(out / name, "results")
    try:
        (out / SERIES_DIR).mkdir(exist_ok=True)  # each finished episode's plot data (eval_resume)
    except OSError as exc:
        raise ConfigError(f"cannot create {out / SERIES_DIR}: {exc.strerror or exc}") from None
    return out


def write_outputs(out: Path, outcome: EvalOutcome, settings: dict, machine: dict) -> dict[str, Path]:
    """results.json, eval.json, results.md and the plots in `out` (with more than one seed in
    settings["seeds"], also summary.json and an over-seeds section in results.md); returns the paths by kind."""
    settings, machine = _stamped(outcome, settings, machine)
    plots = write_plots(out, outcome)
    paths = _write_records(out, outcome, settings, machine, plots)
    text = results_markdown(outcome, settings, machine, plots)
    seeds = settings.get("seeds") or []
    if len(seeds) > 1:
        summary = seeds_summary(outcome)
        paths["summary.json"] = write_json(out / "summary.json", {"seeds": list(seeds), "episodes": summary})
        text = _with_seeds_section(text, outcome, summary, seeds)
    paths["results.md"] = write_text_atomic(out / "results.md", text)
    for name in plots:
        paths[name] = out / name
    return paths


def _stamped(outcome: EvalOutcome, settings: dict, machine: dict) -> tuple[dict, dict]:
    """The settings with the wall time so far and the machine with the load now."""
    return {**settings, "wall_time_s": outcome.wall_time_s}, {**machine, "load_average_end": _load_average()}


def write_records(
    out: Path, outcome: EvalOutcome, settings: dict, machine: dict, plots: Sequence[str] = ()
) -> dict[str, Path]:
    """results.json (the finished episodes' results) and eval.json (settings, machine, each
    episode's spec and status), atomically: at the end, and after each episode as a checkpoint
    that `--resume` reads (dexmpc/runtime/eval_resume.py)."""
    return _write_records(out, outcome, *_stamped(outcome, settings, machine), plots)


def _write_records(
    out: Path, outcome: EvalOutcome, settings: dict, machine: dict, plots: Sequence[str]
) -> dict[str, Path]:
    """`write_records` with settings and machine already stamped (`_stamped`)."""
    ordered = {s.name: outcome.results[s.name] for s in outcome.specs if s.name in outcome.results}
    paths = {"results.json": write_json(out / "results.json", ordered)}
    episodes = {}
    for spec in outcome.specs:
        entry = outcome.results.get(spec.name)
        timing = (entry or {}).get("timing") or {}
        episodes[spec.name] = {
            "spec": asdict(spec),
            "status": "not finished" if entry is None else ("failed" if "error" in entry else "ok"),
            "error": (entry or {}).get("error"),
            "simulated_s": (entry or {}).get("simulated_s"),
            "wall_time_s": timing.get("wall_time_s"),
            "realtime_factor": timing.get("realtime_factor"),
        }
    info = {
        "settings": settings,
        "machine": machine,
        "interrupted": outcome.interrupted,
        "episodes": episodes,
        "plots": list(plots),
    }
    paths["eval.json"] = write_json(out / "eval.json", info)
    return paths


def duration_text(duration: float | None, tasks: Sequence[str], throws: int) -> str:
    """How long the episodes run, in words."""
    if duration is not None:
        return f"{duration:g} s"
    eval_options = {"throws": int(throws)}
    until = {t: get_task_class(t).until_done_text(eval_options) for t in tasks}
    parts = [f"{DEFAULT_EVAL_DURATION_S:g} s"] if not all(until.values()) else []
    parts += [f"{t}: {text}" for t, text in until.items() if text]
    return parts[0] + (f" ({'; '.join(parts[1:])})" if len(parts) > 1 else "")
