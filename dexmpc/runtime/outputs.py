"""Writing results: JSON-safe values, atomic writes, outputs checked before a long run, and
Ctrl-C held while result files are finished."""

from __future__ import annotations

import json
import math
import os
import signal
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from dexmpc.cost.weights import ConfigError


def to_jsonable(obj: Any) -> Any:
    """Plain JSON types: tuples/arrays -> lists, numpy scalars -> float/int, NaN/inf -> None."""
    if isinstance(obj, BaseModel):
        obj = obj.model_dump()
    elif is_dataclass(obj) and not isinstance(obj, type):
        obj = asdict(obj)
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return [to_jsonable(v) for v in (obj.tolist() if isinstance(obj, np.ndarray) else obj)]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


@contextmanager
def atomic_target(path: str | Path) -> Iterator[Path]:
    """A temporary name in `path`'s folder (``~`` expanded) to write to, renamed over `path` when the
    block ends, so a reader never sees half a file; removed if the block fails or is interrupted.
    OSError propagates."""
    path = Path(path).expanduser()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:  # an error or Ctrl-C half-way: no temporary file left behind
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write `text` to `path` (``~`` expanded) atomically (`atomic_target`); ConfigError (one line)
    if it cannot be written."""
    path = Path(path).expanduser()
    try:
        with atomic_target(path) as tmp:
            tmp.write_text(text)
    except OSError as exc:
        raise ConfigError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


def toml_value(value: Any, *, floats: bool = False) -> str:
    """`value` (a number, a string, or a list or tuple of them) as a TOML value; `floats`: every
    number written as a float (weights are floats even when given as 100)."""
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v, floats=floats) for v in value) + "]"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if floats or isinstance(value, float):
        return repr(float(value))
    return str(value)


def save_figure_atomic(fig: Any, path: str | Path) -> Path:
    """A matplotlib figure saved to `path` atomically, in the format its suffix names (.png);
    OSError propagates."""
    path = Path(path).expanduser()
    with atomic_target(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or None)
    return path


def write_json(path: str | Path, data: dict) -> Path:
    """Write `data` (made JSON-safe) to `path`, indented and atomically; ConfigError if it cannot be."""
    return write_text_atomic(path, json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n")


def check_output_path(path: str | Path | None, what: str, suffixes: tuple[str, ...] = ()) -> None:
    """Fail before a long run, not after it, when an output cannot be written: its folder missing
    or not writable (a temporary file is tried there), the path a folder, or (with `suffixes`)
    a name without one of those extensions. ConfigError with a one-line message."""
    if path is None:
        return
    target = Path(path).expanduser()
    if suffixes and target.suffix.lower() not in suffixes:
        raise ConfigError(f"cannot write {what} {path}: the name must end in {' or '.join(suffixes)}")
    if target.is_dir():
        raise ConfigError(f"cannot write {what} {path}: it is a folder")
    parent = target.resolve().parent
    if not parent.is_dir():
        raise ConfigError(f"cannot write {what} {path}: folder {parent} does not exist")
    _probe_folder(parent, f"cannot write {what} {path}")
    if target.exists() and not os.access(target, os.W_OK):
        raise ConfigError(f"cannot write {what} {path}: the file is not writable")


def check_output_folder(folder: str | Path, what: str) -> None:
    """Fail before a long run when files cannot be created in the existing `folder` (``~`` expanded):
    not a folder, or a temporary file cannot be made there. ConfigError with a one-line message."""
    target = Path(folder).expanduser()
    if not target.is_dir():
        raise ConfigError(f"cannot write {what} in {folder}: it is not a folder")
    _probe_folder(target.resolve(), f"cannot write {what} in {folder}")


def _probe_folder(folder: Path, message: str) -> None:
    """ConfigError(`message`: ...) unless a temporary file can be created (and removed) in `folder`."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".dexmpc-write-check-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"{message}: folder {folder} is not writable ({exc.strerror})") from None


@contextmanager
def interrupts_held(*, deliver_after: bool = False) -> Iterator[list[int]]:
    """Hold Ctrl-C and SIGTERM while result files are being finished, so a second Ctrl-C cannot
    leave a half-written file; yields the signals that came meanwhile (the caller is stopping
    anyway, or its result is complete). With ``deliver_after`` those signals are raised again once
    the block is done, so the interrupt still stops the caller, only not halfway through the block.
    Only the main thread can; elsewhere nothing is held."""
    held: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield held
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda signum, _frame: held.append(signum))
    try:
        yield held
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if deliver_after:
        for signum in dict.fromkeys(held):
            signal.raise_signal(signum)
