"""Weight search: an Optuna study over a search space, run on local workers or a Ray cluster.

Strategies: ``grid`` (exhaustive, Optuna's GridSampler), ``cmaes`` (CmaEsSampler), ``tpe``
(TPESampler) and ``random`` (RandomSampler). The search is ask-and-tell: this process (the driver)
asks Optuna for weights, hands each evaluation to an executor, and tells Optuna the score the
moment it arrives, so every finished evaluation is in the storage (SQLite by default) at once.

Resuming: running the same search again (same --study and --storage) loads the study, marks the
evaluations that were running when the previous driver stopped (Ctrl-C, kill -9, crash) as failed
with reason "interrupted", and queues their weights again; nothing that finished is re-run. A study
remembers its settings (task, axis, duration, seeds, strategy, space, and the planner when it is
not the task's default) and refuses different ones.
One driver per study at a time (a heartbeat in the study guards it).

Every evaluation runs with the search's planner settings (`SearchSettings.planner`: `--planner`
and its flags over the task's default planner) and the values of the space's planner axes
(``[planner.NAME]``); the planner config it ran with is the trial's ``planner`` attribute.

Each evaluation's weights, metrics (averaged over seeds; per seed too), wall time and, for a
failure, its reason are the trial's user attributes. The trial's value is the task score
(`dexmpc.tuning.score`).
"""

from __future__ import annotations

import itertools
import math
import os
import socket
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dexmpc.cost.weights import ConfigError
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.planners.sampling import SamplingConfig
from dexmpc.runtime.episode import planner_settings
from dexmpc.runtime.outputs import check_output_folder, to_jsonable, write_json
from dexmpc.runtime.spec import SEED_LIMIT, RunSpec, environment_options
from dexmpc.tasks.registry import get_task_class, make_task
from dexmpc.text import one_line
from dexmpc.tuning import report
from dexmpc.tuning.executors import EvalFn, LocalExecutor, RayExecutor, run_evaluation
from dexmpc.tuning.score import score_formula
from dexmpc.tuning.space import SearchSpace
from dexmpc.tuning.trials import counts_as_finished, finished_trials, is_interrupted, params_key, superseded_numbers

STRATEGIES = ("grid", "cmaes", "tpe", "random")
DEFAULT_OPTIMISER_BUDGET = 30
SETTINGS_ATTR = "dexmpc_settings"
DRIVER_ATTR = "dexmpc_driver"
DRIVER_STALE_S = 60.0  # a driver silent this long is gone
HEARTBEAT_S = 15.0
INTERRUPTED = "interrupted: the search stopped before this evaluation finished"


class SearchInterrupted(Exception):  # not an error: the user stopped the search
    def __init__(self, summary: dict) -> None:
        super().__init__("search interrupted")
        self.summary = summary


@dataclass
class SearchSettings:
    task: str
    space: SearchSpace
    strategy: str = "grid"
    budget: int | None = None  # total finished evaluations in the study; None: grid size / 30
    duration: float = 60.0
    seeds: int = 1
    workers: int | None = 1  # evaluations at a time; None: CPU count (local) or cluster CPUs (Ray)
    ray: str | None = None  # a Ray address ("auto", "local", "host:port", "ray://...")
    storage: str | None = None  # a database URL; None: sqlite:///OUT/search.db
    study: str | None = None  # None: TASK-STRATEGY
    out: Path = Path("search")
    eval_timeout: float | None = None  # None: automatic; 0: none
    axis: str | None = None
    task_options: dict = field(default_factory=dict)
    retry_failed: bool = False
    seed: int = 0  # the samplers' seed
    planner: dict = field(default_factory=dict)  # planner settings over the task's (RunSpec.planner)
    first_seed: int = 0  # the evaluations run seeds first_seed .. first_seed + seeds - 1
    # where the evaluations run (runtime.spec.environment_record): a twin plant, the paper's
    # sensing, a calibrated planning model; {}: our own model with full state. Always lock-step.
    environment: dict = field(default_factory=dict)


@dataclass
class Progress:
    """What a progress display gets after each finished evaluation."""

    total: int
    finished: int
    failed: int
    running: int
    eta_s: float | None
    best_score: float | None
    best_params: dict | None
    last: dict | None = None  # {"trial", "params", "score" or "error"}


ProgressFn = Callable[[Progress], None]


def _optuna():
    try:
        import optuna
    except ImportError:
        raise ConfigError("search needs Optuna: pip install 'dexmpc[search]' (or 'optuna')") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    return optuna


def default_storage(out: Path) -> str:
    return f"sqlite:///{out.expanduser().resolve() / 'search.db'}"


def auto_timeout(duration: float, seeds: int) -> float:
    """Default per-evaluation limit: 120 s plus 5 wall seconds per simulated second."""
    return 120.0 + 5.0 * duration * seeds


def _make_storage(optuna: Any, url: str) -> Any:
    kwargs: dict = {}
    if url.startswith("sqlite"):
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": 60}}
    try:
        return optuna.storages.RDBStorage(url, **kwargs)
    except Exception as exc:  # bad URL, missing driver, unreachable server
        raise ConfigError(f"cannot open the search storage {url!r}: {one_line(exc)}") from None


def _make_sampler(optuna: Any, settings: SearchSettings, n_existing: int) -> Any:
    # a fresh seed per session, so a resumed random/TPE search does not replay its first points
    seed = settings.seed + n_existing
    if settings.strategy == "grid":
        return _grid_sampler(settings.space.grid(), seed=settings.seed)
    if settings.strategy == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
    if settings.strategy == "tpe":
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True)
    if settings.strategy == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise ConfigError(f"unknown strategy {settings.strategy!r}; choose from {', '.join(STRATEGIES)}")


def _grid_sampler(grid: dict, seed: int) -> Any:
    from optuna.samplers import GridSampler

    class AskTellGridSampler(GridSampler):
        """GridSampler whose after_trial does not call study.stop() (which only works inside
        study.optimize()); the driver stops by itself once the grid is done."""

        def after_trial(self, study, trial, state, values) -> None:
            return None

    return AskTellGridSampler(grid, seed=seed)


def _distributions(optuna: Any, space: SearchSpace, strategy: str) -> dict:
    dists = {}
    for axis in space.axes:
        if strategy == "grid":
            values = axis.values or ()
            low, high, log = min(values), max(values), False
        else:
            (low, high), log = axis.bounds(), axis.log
        if axis.integer:
            dists[axis.name] = optuna.distributions.IntDistribution(int(low), int(high), log=log)
        else:
            dists[axis.name] = optuna.distributions.FloatDistribution(low, high, log=log)
    return dists


def _settings_record(settings: SearchSettings, task_described: dict, planner: SamplingConfig | None) -> dict:
    """What a study must be resumed with; `planner`: the search's planner config when it is not the
    task's default (None: the default, not recorded, as in the studies from before planners)."""
    return to_jsonable(
        {
            "task": settings.task,
            "task_options": task_described,
            "strategy": settings.strategy,
            "duration_s": float(settings.duration),
            "seeds": int(settings.seeds),
            "space": settings.space.to_dict(),
            **({"planner": planner.model_dump()} if planner is not None else {}),
            # recorded only when set, so the studies from before them resume
            **({"first_seed": int(settings.first_seed)} if settings.first_seed else {}),
            **({"environment": settings.environment} if settings.environment else {}),
        }
    )


def _check_settings(stored: dict, wanted: dict, study_name: str) -> None:
    for key in [*wanted, *(k for k in stored if k not in wanted)]:
        value = wanted.get(key)
        if stored.get(key) != value:
            shown = "a different search space" if key == "space" else f"{key} = {stored.get(key)!r}"
            asked = "" if key == "space" else f" (this command: {value!r})"
            if key == "planner":
                shown, asked = _planner_difference(stored.get(key), value)
            raise ConfigError(
                f"study {study_name!r} was run with {shown}{asked}; resume it with the same settings "
                "or start a new one with --study NAME"
            )


def _planner_difference(stored: dict | None, wanted: dict | None) -> tuple[str, str]:
    """The planner settings a study was run with and this command's, as far as they differ."""

    def text(planner: dict | None, keys: list[str]) -> str:
        if planner is None:
            return "the task's default planner"
        return ", ".join([f"planner {planner.get('name')}", *(f"{k} = {planner.get(k)!r}" for k in keys)])

    differ = []
    if stored is not None and wanted is not None:
        differ = [k for k in {**stored, **wanted} if k != "name" and stored.get(k) != wanted.get(k)]
    return text(stored, differ), f" (this command: {text(wanted, differ)})"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _claim_driver(study: Any, study_name: str) -> dict:
    me = {"host": socket.gethostname(), "pid": os.getpid(), "beat": time.time()}
    other = study.user_attrs.get(DRIVER_ATTR)
    if other and (other.get("host"), other.get("pid")) != (me["host"], me["pid"]):
        fresh = time.time() - float(other.get("beat", 0)) < DRIVER_STALE_S
        dead_here = other.get("host") == me["host"] and not _pid_alive(int(other.get("pid", 0)))
        if fresh and not dead_here:
            raise ConfigError(
                f"study {study_name!r} is being searched by pid {other.get('pid')} on {other.get('host')} "
                f"(seen {time.time() - float(other['beat']):.0f} s ago); wait for it, stop it, or use --study NAME"
            )
    study.set_user_attr(DRIVER_ATTR, me)
    return me


def _mark_interrupted(study: Any, trial_id: int) -> None:
    from optuna.trial import TrialState

    storage = study._storage
    storage.set_trial_user_attr(trial_id, "interrupted", True)
    storage.set_trial_user_attr(trial_id, "fail_reason", INTERRUPTED)
    storage.set_trial_state_values(trial_id, TrialState.FAIL)


def _prepare_resume(study: Any, space: SearchSpace, retry_failed: bool) -> int:
    """Fail orphaned RUNNING trials and queue their weights again (and, with retry_failed, those of
    failed trials). Returns how many evaluations were queued."""
    from optuna.trial import TrialState

    names = space.names
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        _mark_interrupted(study, t._trial_id)  # its driver is gone (checked by _claim_driver)
    trials = study.get_trials(deepcopy=False)
    superseded = superseded_numbers(trials)
    covered: set = set()
    for t in trials:
        if t.state == TrialState.WAITING:
            covered.add(params_key(t.system_attrs.get("fixed_params", {}), names))
        elif t.state == TrialState.COMPLETE or (counts_as_finished(t, superseded) and not retry_failed):
            covered.add(params_key(t.params, names))
    queued = 0
    for t in trials:
        if t.state != TrialState.FAIL or t.number in superseded or t.user_attrs.get("skipped"):
            continue
        if not (is_interrupted(t) or retry_failed):
            continue
        key = params_key(t.params, names)
        if key is None or key in covered:
            continue
        study.enqueue_trial(dict(t.params), user_attrs={"requeued_from": t.number})
        covered.add(key)
        queued += 1
    return queued


def _best(study: Any) -> tuple[float | None, dict | None, int | None]:
    from optuna.trial import TrialState

    best = None
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        if best is None or t.value > best.value:
            best = t
    if best is None:
        return None, None, None
    return float(best.value), dict(best.params), best.number


def _make_executor(settings: SearchSettings, fn: EvalFn, timeout: float | None, remaining: int):
    """Ray, or local worker processes: as many as asked (default: CPU count), but no more than the
    evaluations left or the CPUs (one single-threaded evaluation per core)."""
    if settings.ray:
        return RayExecutor(fn, settings.ray, timeout=timeout, capacity=settings.workers)
    cpus = os.cpu_count() or 1
    return LocalExecutor(fn, max(1, min(settings.workers or cpus, cpus, remaining)), timeout=timeout)


def run_search(
    settings: SearchSettings,
    *,
    on_progress: ProgressFn | None = None,
    on_start: Callable[[dict], None] | None = None,
    fn: EvalFn = run_evaluation,
) -> dict:
    """Run (or resume) the search; write the reports into settings.out; return a summary dict.

    Raises ConfigError / TaskError for bad settings and SearchInterrupted (with the summary) on
    Ctrl-C, after failing the running evaluations as interrupted and writing the reports.
    """

    task_cls = get_task_class(settings.task)  # the registry's error for unknown tasks
    score_formula(settings.task)
    if settings.strategy not in STRATEGIES:
        raise ConfigError(f"unknown strategy {settings.strategy!r}; choose from {', '.join(STRATEGIES)}")
    if not (isinstance(settings.duration, int | float) and math.isfinite(settings.duration) and settings.duration > 0):
        raise ConfigError(f"duration must be a positive number of seconds (got {settings.duration})")
    if settings.seeds < 1 or (settings.workers is not None and settings.workers < 1):
        raise ConfigError("seeds and workers must be >= 1")
    if settings.first_seed < 0 or settings.first_seed + settings.seeds > SEED_LIMIT:
        raise ConfigError(f"seeds must lie in 0 .. {SEED_LIMIT - 1} (first seed {settings.first_seed})")
    space = settings.space
    options = dict(settings.task_options)
    if settings.axis is not None:
        options["axis"] = settings.axis
    environment = environment_options(settings.environment)
    # a bad plant, model file or hand-parameter file fails now, not in every worker
    RunSpec(
        settings.task,
        axis=settings.axis,
        duration=settings.duration,
        seed=settings.first_seed,
        task_options=settings.task_options,
        **environment,
    )
    if "plant" in environment:
        environment["plant"].check_model_loads()
    base_cost, base_planner = task_cls.defaults_for(**options)  # per-option defaults (rolling: per axis)
    planner_model = build_scene(SceneOptions(**task_cls.scene_overrides)).model if settings.planner else None
    planner = planner_settings(base_planner, settings.planner, planner_model)  # type: ignore[arg-type]
    space.check_planner(planner)
    if settings.strategy == "grid":
        space.grid()  # every axis needs values
        size = space.grid_size
        total = settings.budget if settings.budget is not None else size
        if total > size:
            raise ConfigError(f"--budget {total} is more than the grid's {size} combinations")
    else:
        for axis in space.axes:
            axis.bounds()
        total = settings.budget if settings.budget is not None else DEFAULT_OPTIMISER_BUDGET
    if total < 1:
        raise ConfigError(f"budget must be >= 1 (got {total})")
    # a bad axis or option fails now, not in every worker; describe() is the canonical record

    task_described = make_task(settings.task, build_scene(SceneOptions()), base_cost, **options).describe()

    optuna = _optuna()
    from optuna.trial import TrialState

    out = settings.out.expanduser()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create output folder {out}: {exc.strerror or exc}") from None
    check_output_folder(out, "the search outputs")  # now, not when the reports are written at the end
    storage_url = settings.storage or default_storage(out)
    study_name = settings.study or f"{settings.task}-{settings.strategy}"
    storage = _make_storage(optuna, storage_url)
    try:
        existing = optuna.load_study(study_name=study_name, storage=storage)
        n_existing = len(existing.get_trials(deepcopy=False))
    except KeyError:
        n_existing = 0
    study = optuna.create_study(
        storage=storage,
        study_name=study_name,
        sampler=_make_sampler(optuna, settings, n_existing),
        direction="maximize",
        load_if_exists=True,
    )
    wanted = _settings_record(settings, task_described, None if planner == base_planner else planner)
    stored = study.user_attrs.get(SETTINGS_ATTR)
    if stored is None:
        if n_existing:
            raise ConfigError(f"study {study_name!r} in {storage_url} is not a dexmpc search; use --study NAME")
        study.set_user_attr(SETTINGS_ATTR, wanted)
    else:
        _check_settings(stored, wanted, study_name)
    driver = _claim_driver(study, study_name)
    requeued = _prepare_resume(study, space, settings.retry_failed)

    timeout = (
        auto_timeout(settings.duration, settings.seeds) if settings.eval_timeout is None else settings.eval_timeout
    )
    timeout = timeout or None
    finished = len(finished_trials(study))
    failed = sum(t.state == TrialState.FAIL for t in finished_trials(study))
    best_score, best_params, _ = _best(study)
    names = space.names
    done_keys = {params_key(t.params, names) for t in finished_trials(study)}
    dists = _distributions(optuna, space, settings.strategy)
    request_base = {
        "task": settings.task,
        "axis": settings.axis,
        "duration": float(settings.duration),
        "seeds": int(settings.seeds),
        "task_options": dict(settings.task_options),
        "first_seed": int(settings.first_seed),
        "environment": dict(settings.environment),
    }
    has_planner = bool(settings.planner or space.planner_axes)

    start_info = {
        "study": study_name,
        "storage": storage_url,
        "total": total,
        "finished_before": finished,
        "requeued": requeued,
        "timeout_s": timeout,
        "strategy": settings.strategy,
    }
    session_start = time.perf_counter()
    ran: list[dict] = []  # this session's finished evaluations
    running: dict[int, Any] = {}  # trial number -> Trial
    executor = None
    interrupted = False
    last_beat = time.time()

    def progress(last: dict | None) -> None:
        if on_progress is None:
            return
        elapsed = time.perf_counter() - session_start
        remaining = max(total - finished, 0)
        eta = elapsed / len(ran) * remaining if ran else None
        on_progress(Progress(total, finished, failed, len(running), eta, best_score, best_params, last))

    try:
        if finished < total:
            executor = _make_executor(settings, fn, timeout, total - finished)
            start_info["executor"] = executor.description
            start_info["capacity"] = executor.capacity
        if on_start is not None:
            on_start(start_info)
        progress(None)
        while executor is not None:
            while len(running) < executor.capacity and finished + len(running) < total:
                trial = study.ask(dists)
                params = {n: float(trial.params[n]) for n in names}
                key = params_key(params, names)
                if settings.strategy == "grid" and (
                    key in done_keys or key in {params_key(t.params, names) for t in running.values()}
                ):
                    # the sampler handed out a point already done (it should not): skip it
                    trial.set_user_attr("fail_reason", "duplicate grid point, skipped")
                    trial.set_user_attr("skipped", True)
                    study.tell(trial, state=TrialState.FAIL)
                    if not _enqueue_missing_grid(study, space, done_keys, running, names):
                        total = finished + len(running)  # every point is done or running
                    continue
                cost = space.apply(params, base_cost)
                trial.set_user_attr("weights", cost.weights.model_dump(mode="json"))
                trial.set_user_attr("seeds", int(settings.seeds))
                trial.set_user_attr("duration_s", float(settings.duration))
                request = {**request_base, "cost": cost.model_dump(mode="json")}
                if has_planner:
                    request["planner"] = {**settings.planner, **space.planner_values(params)}
                    trial.set_user_attr("planner_settings", request["planner"])
                executor.submit(trial.number, request)
                running[trial.number] = trial
            if not running:
                break
            for outcome in executor.poll(1.0):
                trial = running.pop(outcome.key)
                record: dict = {"trial": trial.number, "params": dict(trial.params), "wall_s": outcome.wall_s}
                result = outcome.result or {}
                score = result.get("score") if outcome.ok else None
                if outcome.ok and (score is None or not math.isfinite(score)):
                    outcome.ok, outcome.error = False, f"score is not a finite number ({score})"
                trial.set_user_attr("wall_s", float(outcome.wall_s))
                if outcome.ok:
                    trial.set_user_attr("metrics", result.get("metrics", {}))
                    trial.set_user_attr("metrics_per_seed", result.get("per_seed", []))
                    trial.set_user_attr("simulated_s", result.get("simulated_s"))
                    trial.set_user_attr("cpu_s", result.get("cpu_s"))
                    if "planner" in result:
                        trial.set_user_attr("planner", result["planner"])
                    if settings.environment:
                        trial.set_user_attr("plant", result.get("plant"))
                    trial.set_user_attr("seeds_run", result.get("seeds"))
                    study.tell(trial, float(score))
                    record["score"] = float(score)
                    record["simulated_s"] = result.get("simulated_s")
                    record["cpu_s"] = result.get("cpu_s")
                    if best_score is None or score > best_score:
                        best_score, best_params = float(score), dict(trial.params)
                else:
                    if outcome.result and outcome.result.get("metrics"):
                        trial.set_user_attr("metrics", outcome.result["metrics"])
                    trial.set_user_attr("fail_reason", outcome.error or "unknown failure")
                    study.tell(trial, state=TrialState.FAIL)
                    record["error"] = outcome.error
                    failed += 1
                finished += 1
                done_keys.add(params_key(trial.params, names))
                ran.append(record)
                progress(record)
            if time.time() - last_beat > HEARTBEAT_S:
                driver["beat"] = last_beat = time.time()
                study.set_user_attr(DRIVER_ATTR, driver)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if executor is not None:
            executor.shutdown()
        for trial in running.values():
            try:
                _mark_interrupted(study, trial._trial_id)
            except Exception:  # the storage may be what failed; the next run cleans up
                pass
        try:
            study.set_user_attr(DRIVER_ATTR, None)
        except Exception:
            pass

    session_wall = time.perf_counter() - session_start
    outputs = report.write_reports(study, space, settings, out, score_formula(settings.task))
    summary = _summary(study, settings, start_info, ran, session_wall, outputs, interrupted)

    write_json(out / "search.json", summary)
    if interrupted:
        raise SearchInterrupted(summary)
    return summary


def _enqueue_missing_grid(study: Any, space: SearchSpace, done: set, running: dict, names: list[str]) -> bool:
    """Queue one grid point that is neither finished, running nor queued; False if there is none."""
    from optuna.trial import TrialState

    taken = set(done) | {params_key(t.params, names) for t in running.values()}
    for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING,)):
        taken.add(params_key(t.system_attrs.get("fixed_params", {}), names))
    grid = space.grid()
    for combo in itertools.product(*(grid[n] for n in names)):
        if tuple(float(v) for v in combo) not in taken:
            study.enqueue_trial(dict(zip(names, combo, strict=True)))
            return True
    return False


def _summary(
    study: Any,
    settings: SearchSettings,
    start: dict,
    ran: list[dict],
    wall: float,
    outputs: dict,
    interrupted: bool,
) -> dict:
    from optuna.trial import TrialState

    fin = finished_trials(study)
    complete = [t for t in fin if t.state == TrialState.COMPLETE]
    best = max(complete, key=lambda t: t.value) if complete else None
    evals_wall = [r["wall_s"] for r in ran if "score" in r]
    evals_sim = [r.get("simulated_s") or 0.0 for r in ran if "score" in r]
    workers = start.get("capacity") or settings.workers
    evals_cpu = [r.get("cpu_s") or 0.0 for r in ran if "score" in r]
    wall_per_sim = sum(evals_wall) / sum(evals_sim) if sum(evals_sim) > 0 else None
    cpu_per_sim = sum(evals_cpu) / sum(evals_sim) if sum(evals_sim) > 0 and all(evals_cpu) else None
    return {
        "study": start["study"],
        "storage": start["storage"],
        "strategy": settings.strategy,
        "task": settings.task,
        "axis": settings.axis,
        "duration_s": settings.duration,
        "seeds": settings.seeds,
        "workers": workers,
        "executor": start.get("executor"),
        "total": start["total"],
        "finished": len(fin),
        "complete": len(complete),
        "failed": len(fin) - len(complete),
        "finished_before": start["finished_before"],
        "requeued": start["requeued"],
        "ran_now": len(ran),
        "failed_now": sum("error" in r for r in ran),
        "session_wall_s": wall,
        "wall_per_evaluation_s": wall / len(ran) if ran else None,
        # per worker: wall seconds per simulated second of one evaluation (includes scene building)
        "eval_wall_per_simulated_s": wall_per_sim,
        # CPU seconds per simulated second of one evaluation: what an idle core would take
        "eval_cpu_per_simulated_s": cpu_per_sim,
        "interrupted": interrupted,
        "best": None
        if best is None
        else {
            "trial": best.number,
            "score": best.value,
            "params": dict(best.params),
            "weights": best.user_attrs.get("weights"),
            **({"planner": best.user_attrs["planner"]} if "planner" in best.user_attrs else {}),
            "metrics": best.user_attrs.get("metrics"),
        },
        "outputs": {k: str(v) for k, v in outputs.items()},
    }
