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


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write `text` to `path` (``~`` expanded) through a temporary file in the same folder renamed
    over it, so a reader never sees half a file; ConfigError (one line) if it cannot be written."""
    path = Path(path).expanduser()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:  # Ctrl-C half-way: no temporary file left behind
        tmp.unlink(missing_ok=True)
        raise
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
    try:
        fd, probe = tempfile.mkstemp(dir=parent, prefix=".dexmpc-write-check-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"cannot write {what} {path}: folder {parent} is not writable ({exc.strerror})") from None
    if target.exists() and not os.access(target, os.W_OK):
        raise ConfigError(f"cannot write {what} {path}: the file is not writable")


@contextmanager
def interrupts_held() -> Iterator[list[int]]:
    """Hold Ctrl-C and SIGTERM while result files are being finished, so a second Ctrl-C cannot
    leave a half-written file; yields the signals that came meanwhile (the caller is stopping
    anyway, or its result is complete). Only the main thread can; elsewhere nothing is held."""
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
