"""Shared fixtures. MUJOCO_GL must be set before anything imports mujoco."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import mujoco
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
OFFICIAL_MODEL = Path("models") / "faive_hand_p0" / "faive_hand.xml"


def one_error_line(err: str) -> str:
    """The only line of `err`, a `dexmpc: error: ...` line (fails otherwise)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("dexmpc: error: "), err
    return lines[0]


def rolling_search_settings(tmp_path: Path, space: dict, **over):
    """A rolling search over `space` (a search-space table) with 0.1-s evaluations on one worker,
    its outputs and study in tmp_path / "out", study "s"; `over` replaces any of those."""
    from dexmpc.tasks.rolling import RollingTask
    from dexmpc.tuning.search import SearchSettings
    from dexmpc.tuning.space import parse_space

    values = dict(
        task="rolling",
        space=parse_space(space, RollingTask.default_cost),
        duration=0.1,
        workers=1,
        out=tmp_path / "out",
        study="s",
    )
    values.update(over)
    return SearchSettings(**values)


def search_study(settings):
    """The Optuna study a search with `settings` stored (in its default storage)."""
    import optuna

    return optuna.load_study(study_name=settings.study, storage=f"sqlite:///{settings.out.resolve() / 'search.db'}")


@pytest.fixture(scope="module")
def scene():
    """Our hand's ball scene (modules that need another define their own `scene`)."""
    from dexmpc.models.scene import build_scene

    return build_scene()


@pytest.fixture(scope="module")
def backend(scene):
    """Rollouts on `scene`, two threads."""
    from dexmpc.planners.rollout_backend import RolloutBackend

    with RolloutBackend(scene.model, nthread=2) as b:
        yield b


def ball_in_motion(scene) -> mujoco.MjData:
    """The planner tests' start: hand at rest in the hold pose, ball in the palm with a small
    velocity, after mj_forward."""
    import numpy as np

    from dexmpc.tasks.base import HOLD_POSE

    data = mujoco.MjData(scene.model)
    scene.reset(data, np.random.default_rng(0))
    data.qvel[scene.ball_qvel] = [0.02, -0.01, 0.0, 0.5, -1.0, 0.3]
    data.ctrl[:] = HOLD_POSE
    mujoco.mj_forward(scene.model, data)
    return data


@pytest.fixture(scope="session")
def offscreen_rendering() -> None:
    """Skips the test when MuJoCo cannot render offscreen here (no EGL/OpenGL driver)."""
    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
    try:
        mujoco.Renderer(model, height=32, width=32).close()
    except Exception as exc:
        pytest.skip(f"offscreen rendering unavailable (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {exc}")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The shared folder beside the repo: $DEXMPC_SHARED if set and present, else ../shared.

    The path may not exist (dexmpc does not ship it); fixtures that need a file in it skip.
    """
    candidates = []
    if os.environ.get("DEXMPC_SHARED"):
        candidates.append(Path(os.environ["DEXMPC_SHARED"]).expanduser())
    candidates.append(REPO_ROOT.parent / "shared")
    for path in candidates:
        if path.is_dir():
            return path.resolve()
    return candidates[0]


@pytest.fixture(scope="session")
def official_model_path(shared_dir: Path) -> Path:
    """The authors' P0 MJCF; skips the test when it is not there."""
    path = shared_dir / OFFICIAL_MODEL
    if not path.is_file():
        pytest.skip(
            f"official P0 MJCF not found at {path}: these tests need ../shared/models/faive_hand_p0 "
            "(not shipped with dexmpc)"
        )
    return path
