"""The fit: our model's parameters that best predict logged ball motion (CMA-ES, Optuna's).

The parameters and their bounds are data (parameters.toml, or a file of the same form); a candidate
is scored by the mean 0.25-s prediction error (replay.py) over the fit logs' windows. The study
lives in an Optuna storage (SQLite with --study), so a run stopped half-way resumes; its first
trial is the model as it is (every parameter at its default, or at an earlier calibration's
values given as the start), the "before".
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dexmpc.calibration.log import RunLog
from dexmpc.calibration.params import HandCalibration, overridable_fields
from dexmpc.calibration.replay import Windows, errors_mm, log_windows, predict
from dexmpc.cost.weights import ConfigError, read_toml
from dexmpc.models.official import ModelLoadError
from dexmpc.models.p0_params import HandParams
from dexmpc.models.scene import Scene, SceneOptions, build_scene
from dexmpc.models.variations import PARAMETERS
from dexmpc.plants.twin import PERTURBATIONS, perturb_model

STUDY_NAME = "calibrate"
FAILED_ERROR_MM = 1e6  # a candidate whose model does not compile or blows up


@dataclass(frozen=True)
class Parameter:
    """One fittable parameter: a HandParams value (target "hand", `index` into a tuple field) or a
    physics factor (target "physics"), searched in [low, high] (log-uniformly with `log`)."""

    name: str
    target: str
    field: str
    low: float
    high: float
    log: bool = False
    index: int | None = None
    fitted_by_default: bool = False
    needs: tuple[str, ...] = ()

    @property
    def default(self) -> float:
        """The value that leaves the model as it is."""
        return self.value_in(None)

    def value_in(self, start: HandCalibration | None) -> float:
        """The value in an earlier calibration `start` (None: our drawing's model)."""
        if self.target == "physics":
            return float(start.physics.get(self.field, 1.0)) if start else 1.0
        value = getattr(start.hand if start else HandParams(), self.field)
        return float(value[self.index] if self.index is not None else value)


def default_parameters_path() -> Path:
    return Path(str(resources.files("dexmpc.calibration") / "parameters.toml"))


def _bound(entry: dict, key: str, name: str) -> float:
    value = entry.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"parameter {name}: {key} must be a finite number (got {value!r})")
    return float(value)


def load_parameters(path: str | Path | None = None) -> dict[str, Parameter]:
    """The parameter table at `path` (None: the shipped one); ConfigError (one line, naming the file)
    for an unknown target or field, bounds that are empty or inverted, or a default outside them."""
    path = path or default_parameters_path()
    data = read_toml(path, "calibration parameters")
    fields_ = overridable_fields()
    out: dict[str, Parameter] = {}
    try:
        if not data:
            raise ConfigError("no parameters in the file")
        for name, entry in data.items():
            if not isinstance(entry, dict):
                raise ConfigError(f"parameter {name} must be a table ([{name}])")
            unknown = set(entry) - {"target", "field", "index", "low", "high", "log", "default", "needs"}
            if unknown:
                raise ConfigError(f"parameter {name}: unknown key {sorted(unknown)[0]!r}")
            target = entry.get("target")
            field = entry.get("field", name)
            index = entry.get("index")
            if target == "hand":
                if field not in fields_:
                    raise ConfigError(f"parameter {name}: {field!r} is not a HandParams value")
                size = len(fields_[field]) if isinstance(fields_[field], tuple) else None
                if (size is None) != (index is None) or (
                    size is not None and not (isinstance(index, int) and 0 <= index < size)
                ):
                    raise ConfigError(
                        f"parameter {name}: index must pick one of {field}'s {size} values"
                        if size
                        else f"parameter {name}: {field} takes no index"
                    )
            elif target == "physics":
                if field not in PERTURBATIONS:
                    raise ConfigError(
                        f"parameter {name}: {field!r} is not a physics factor ({', '.join(PERTURBATIONS)})"
                    )
            else:
                raise ConfigError(f'parameter {name}: target must be "hand" or "physics" (got {target!r})')
            low, high = _bound(entry, "low", name), _bound(entry, "high", name)
            if not low < high:
                raise ConfigError(
                    f"parameter {name}: bounds [{low:g}, {high:g}] are empty or inverted (need low < high)"
                )
            log = bool(entry.get("log", False))
            if log and low <= 0:
                raise ConfigError(f"parameter {name}: log bounds must be positive (got low = {low:g})")
            limits = PARAMETERS[field].limits if target == "physics" else None
            if limits is not None and not (limits[0] <= low and high <= limits[1]):
                raise ConfigError(f"parameter {name}: factor bounds must lie in [{limits[0]:g}, {limits[1]:g}]")
            needs = entry.get("needs", [])
            if not isinstance(needs, list) or not all(isinstance(n, str) for n in needs):
                raise ConfigError(f"parameter {name}: needs must be a list of log field names")
            param = Parameter(
                name, target, field, low, high, log, index, bool(entry.get("default", False)), tuple(needs)
            )
            if not low <= param.default <= high:
                raise ConfigError(
                    f"parameter {name}: bounds [{low:g}, {high:g}] leave out the model's value {param.default:g}"
                )
            out[name] = param
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return out


def select_parameters(
    table: dict[str, Parameter], names: Sequence[str] | None, logs: Sequence[RunLog]
) -> list[Parameter]:
    """The parameters to fit (None: those fitted by default), each identifiable from every log;
    ConfigError (one line) for an unknown name or one a log cannot identify."""
    if names is None:
        chosen = [p for p in table.values() if p.fitted_by_default]
    else:
        chosen = []
        for name in names:
            if name not in table:
                raise ConfigError(f"unknown calibration parameter {name!r}; choose from {', '.join(table)}")
            if table[name] not in chosen:
                chosen.append(table[name])
    if not chosen:
        raise ConfigError("no parameters to fit (give --params)")
    for param in chosen:
        for log in logs:
            lacking = [f for f in param.needs if f not in log.fields]
            if lacking:
                raise ConfigError(
                    f"parameter {param.name} cannot be fitted from {log.path}: the log has no {', '.join(lacking)}"
                )
    return chosen


def start_values(params: Sequence[Parameter], start: HandCalibration | None) -> dict[str, float]:
    """The parameters' values in `start` (None: our drawing's), where the fit begins; ConfigError
    (one line) for a value outside its bounds."""
    values = {p.name: p.value_in(start) for p in params}
    for p in params:
        if not p.low <= values[p.name] <= p.high:
            raise ConfigError(
                f"the start's {p.name} = {values[p.name]:g} lies outside its bounds [{p.low:g}, {p.high:g}]"
            )
    return values


def overrides(
    params: Sequence[Parameter], values: dict[str, float], start: HandCalibration | None = None
) -> tuple[dict[str, Any], dict[str, float]]:
    """(HandParams overrides, physics factors) of a candidate `values` {name: value}: the fitted
    parameters over what `start` (an earlier calibration, or None) sets."""
    hand: dict[str, Any] = start.hand_changes() if start else {}
    physics: dict[str, float] = dict(start.physics) if start else {}
    defaults = start.hand if start else HandParams()
    for p in params:
        value = float(values[p.name])
        if p.target == "physics":
            physics[p.field] = value
        elif p.index is None:
            hand[p.field] = value
        else:
            items = list(hand.get(p.field, getattr(defaults, p.field)))
            items[p.index] = value
            hand[p.field] = tuple(items)
    return hand, physics


def candidate_scene(log: RunLog, hand: dict[str, Any], physics: dict[str, float]) -> Scene:
    """Our model in the log's scene (tilt, timestep, ball), with the candidate's parameters."""
    opts = log.scene
    scene = build_scene(
        SceneOptions(
            tilt_deg=float(opts.get("tilt_deg", SceneOptions.tilt_deg)),
            timestep=float(opts.get("timestep", SceneOptions.timestep)),
            ball_radius=float(opts.get("ball_radius", SceneOptions.ball_radius)),
            ball_mass=float(opts.get("ball_mass", SceneOptions.ball_mass)),
            hand_params=replace(HandParams(), **hand),
        )
    )
    if physics:
        perturb_model(scene, physics)
    return scene


class Problem:
    """The prediction error of candidates over a set of logs' windows."""

    def __init__(
        self, logs: Sequence[RunLog], window_s: float, stride: int = 1, start: HandCalibration | None = None
    ) -> None:
        self.start = start  # an earlier calibration the candidates change (None: our drawing's model)
        self.windows = [log_windows(log, window_s, stride) for log in logs]
        if not any(len(w.starts) for w in self.windows):
            raise ConfigError(f"the logs have no {window_s:g}-s window with an observed ball (too short?)")

    def predictions(self, params: Sequence[Parameter], values: dict[str, float]) -> list[np.ndarray]:
        hand, physics = overrides(params, values, self.start)
        return [predict(candidate_scene(w.log, hand, physics), w) for w in self.windows]

    def error_mm(self, params: Sequence[Parameter], values: dict[str, float]) -> float:
        """Mean distance (mm) over every predicted point; FAILED_ERROR_MM for a model that fails."""
        try:
            predicted = self.predictions(params, values)
        except ModelLoadError:
            return FAILED_ERROR_MM
        distances = np.concatenate([errors_mm(p, w) for p, w in zip(predicted, self.windows, strict=True)])
        value = float(distances.mean()) if distances.size else FAILED_ERROR_MM
        return value if math.isfinite(value) else FAILED_ERROR_MM

    @property
    def window_count(self) -> int:
        return int(sum(len(w.starts) for w in self.windows))


@dataclass(frozen=True)
class FitSettings:
    params: list[Parameter]
    trials: int = 60
    workers: int = 1
    storage: str | None = None  # an Optuna storage URL (None: in memory)
    seed: int = 0
    fingerprint: dict | None = None  # what the study was started for (logs, window, parameters)
    # CMA-ES's first step as a fraction of each parameter's range; None: Optuna's 1/6. A refinement
    # (--start near the answer) wants less, or the first generations only search far from it.
    step: float | None = None


@dataclass(frozen=True)
class FitResult:
    values: dict[str, float]
    error_mm: float
    trials: int


def _optuna() -> Any:
    from dexmpc.tuning.search import _optuna as load

    return load()


def fit(problem: Problem, settings: FitSettings, on_trial: Callable[[int, float], None] | None = None) -> FitResult:
    """CMA-ES over `settings.params` from their values in `problem.start` (our model's, without one)
    until the study has `trials` finished trials (a resumed study runs only the rest); ConfigError
    for a study of another fit or a start outside the bounds."""
    optuna = _optuna()
    from optuna.trial import TrialState

    params = settings.params
    defaults = start_values(params, problem.start)
    storage = None
    if settings.storage:
        from dexmpc.tuning.search import _make_storage

        storage = _make_storage(optuna, settings.storage)
    with warnings.catch_warnings():  # x0, sigma0 are deprecated in Optuna 5 but still set CMA-ES's start
        warnings.simplefilter("ignore")
        sampler = optuna.samplers.CmaEsSampler(
            x0=defaults, sigma0=settings.step, seed=settings.seed, warn_independent_sampling=False
        )
        study = optuna.create_study(
            study_name=STUDY_NAME, storage=storage, sampler=sampler, direction="minimize", load_if_exists=True
        )
    fingerprint = settings.fingerprint or {}
    if study.trials:
        stored = study.user_attrs.get("fit")
        if stored is not None and stored != fingerprint:
            raise ConfigError("the study file holds another fit (other logs, window or parameters); give a new --study")
    else:
        study.set_user_attr("fit", fingerprint)
        study.enqueue_trial(defaults)

    def objective(trial: Any) -> float:
        values = {p.name: trial.suggest_float(p.name, p.low, p.high, log=p.log) for p in params}
        error = problem.error_mm(params, values)
        if on_trial is not None:
            on_trial(trial.number, error)
        return error

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if any(t.state == TrialState.WAITING for t in study.trials):
            # the model as it is, alone: parallel workers would both take the one queued trial
            study.optimize(objective, n_trials=1, n_jobs=1, catch=())
        done = sum(t.state == TrialState.COMPLETE for t in study.trials)
        remaining = settings.trials - done
        if remaining > 0:
            study.optimize(objective, n_trials=remaining, n_jobs=settings.workers, catch=())
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    if not complete:
        raise ConfigError("the calibration finished no trial")
    best = min(complete, key=lambda t: t.value)
    return FitResult({p.name: float(best.params[p.name]) for p in params}, float(best.value), len(complete))


__all__ = [
    "FitResult",
    "FitSettings",
    "Parameter",
    "Problem",
    "Windows",
    "candidate_scene",
    "default_parameters_path",
    "fit",
    "load_parameters",
    "overrides",
    "select_parameters",
    "start_values",
]
