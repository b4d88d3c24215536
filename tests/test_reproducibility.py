"""What the figures' reproducibility rests on: the pinned environment and the versions each run records."""

from __future__ import annotations

import json
import platform
from pathlib import Path

import mujoco
import numpy as np
from packaging.requirements import Requirement

import dexmpc
from dexmpc.cli.main import main

CONSTRAINTS = Path(__file__).resolve().parents[1] / "constraints" / "measured-2026-12.txt"


def _pins(path: Path) -> dict[str, Requirement]:
    lines = (line.split("#", 1)[0].strip() for line in path.read_text().splitlines())
    requirements = [Requirement(line) for line in lines if line]  # raises on a line pip would reject
    return {req.name.lower(): req for req in requirements}


def test_constraints_file_pins_mujoco_and_numpy_exactly():
    pins = _pins(CONSTRAINTS)
    for name in ("mujoco", "numpy"):
        specs = list(pins[name].specifier)
        assert len(specs) == 1 and specs[0].operator == "==", (name, str(pins[name]))


def test_run_json_records_the_versions_it_ran_with(tmp_path):
    out = tmp_path / "run.json"
    assert main(["run", "rolling", "--duration", "0.1", "--seed", "0", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["environment"] == {
        "dexmpc": dexmpc.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }
