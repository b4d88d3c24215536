"""An evaluation that survives being stopped. After each finished episode, `dexmpc eval` writes its
result to results.json and eval.json (atomically) and its plot data to ``series/NAME.npz``, so a
killed evaluation keeps what it finished; `dexmpc eval --resume` keeps the finished episodes of the
evaluation in its --out folder, when that evaluation planned exactly the same episodes on the same
MuJoCo version, and runs only the others (failed ones run again).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from dexmpc.cost.weights import ConfigError
from dexmpc.runtime.outputs import atomic_target, to_jsonable

SERIES_DIR = "series"
_TERM = "terms."  # an npz key of one cost term's series
_META = "meta"  # the npz key of the numbers and words (a target height, the axis), as JSON


def save_series(out: Path, name: str, series: Mapping[str, Any]) -> Path:
    """One episode's plot data (arrays, the drop times, a dict of term series, numbers and words)
    as ``out/series/NAME.npz``, written atomically; ConfigError (one line) if it cannot be."""
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {}
    for key, value in series.items():
        if key == "terms":
            arrays.update({_TERM + term: np.asarray(values, dtype=float) for term, values in value.items()})
        elif value is None or isinstance(value, str) or np.ndim(value) == 0:
            meta[key] = to_jsonable(value)
        else:
            arrays[key] = np.asarray(value, dtype=float)
    arrays[_META] = np.asarray(json.dumps(meta))
    path = out / SERIES_DIR / f"{name}.npz"
    try:
        path.parent.mkdir(exist_ok=True)
        with atomic_target(path) as tmp, open(tmp, "wb") as handle:
            np.savez_compressed(handle, **arrays)
    except OSError as exc:
        raise ConfigError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


def clear_series(out: Path) -> None:
    """Remove the plot data an earlier evaluation in `out` saved (a fresh evaluation starts there)."""
    for path in (out / SERIES_DIR).glob("*.npz"):
        path.unlink(missing_ok=True)


def load_series(out: Path, name: str) -> dict[str, Any] | None:
    """What `save_series` wrote for `name` (None if there is none or it does not read)."""
    path = out / SERIES_DIR / f"{name}.npz"
    try:
        with np.load(path) as stored:
            arrays = {key: stored[key] for key in stored.files}
    except (OSError, ValueError, EOFError):
        return None
    series: dict[str, Any] = {"terms": {}}
    for key, value in arrays.items():
        if key == _META:
            series.update(json.loads(str(value)))
        elif key.startswith(_TERM):
            series["terms"][key.removeprefix(_TERM)] = value
        elif key == "drop_times":
            series[key] = [float(t) for t in value]
        else:
            series[key] = value
    return series


def _as_stored(value: Any) -> Any:
    """`value` as eval.json holds it once read back (tuples as lists, dataclasses as dicts)."""
    return json.loads(json.dumps(to_jsonable(value)))


def finished_episodes(out: Path, specs: Sequence[Any], mujoco_version: str) -> tuple[dict[str, dict], dict[str, dict]]:
    """The results and plot data of the episodes among `specs` that the evaluation in `out`
    finished; ({}, {}) if `out` holds none. ConfigError (one line) if `out` holds an evaluation of
    other episodes or settings, or one run on another MuJoCo version, whose results must not be
    mixed with these."""
    info_path, results_path = out / "eval.json", out / "results.json"
    if not info_path.exists():
        return {}, {}
    try:
        info = json.loads(info_path.read_text())
        results = json.loads(results_path.read_text()) if results_path.exists() else {}
        recorded = {name: episode["spec"] for name, episode in info["episodes"].items()}
        version = info.get("machine", {}).get("mujoco")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ConfigError(f"--resume: cannot read the evaluation in {out} ({type(exc).__name__}: {exc})") from None
    planned = {spec.name: _as_stored(asdict(spec)) for spec in specs}
    if set(recorded) != set(planned):
        raise ConfigError(
            f"--resume: {out} holds an evaluation of other episodes ({', '.join(sorted(recorded)) or 'none'}); "
            "give another --out, or leave out --resume to start over"
        )
    differing = [name for name in planned if recorded[name] != planned[name]]
    if differing:
        raise ConfigError(
            f"--resume: {out} holds an evaluation with other settings for {', '.join(differing)} "
            "(duration, seed, weights, planner or plant); give another --out, or leave out --resume to start over"
        )
    if version != mujoco_version:
        raise ConfigError(
            f"--resume: the evaluation in {out} ran on MuJoCo {version}, this is {mujoco_version}; "
            "give another --out, or leave out --resume to start over"
        )
    kept_results: dict[str, dict] = {}
    kept_series: dict[str, dict] = {}
    for name in planned:
        entry = results.get(name)
        if not isinstance(entry, dict) or "error" in entry or entry.get("interrupted"):
            continue
        series = load_series(out, name)
        if series is None:  # its plot data is gone: run it again rather than leave a hole in the plots
            continue
        kept_results[name], kept_series[name] = entry, series
    return kept_results, kept_series
