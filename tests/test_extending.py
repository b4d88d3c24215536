"""Tasks own their knowledge: no task names outside dexmpc/tasks/, the paper's weights once, and
the docs' example task really runs."""

from __future__ import annotations

import ast
import importlib.util
import re
from pathlib import Path

import pytest

from dexmpc.cost.weights import load_cost_config
from dexmpc.tasks import registry
from dexmpc.tasks.base import Task, TaskError
from dexmpc.tasks.flipping import FlippingArmTask, FlippingTask

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "dexmpc"
EXAMPLE = ROOT / "examples" / "tasks" / "hold_still.py"


def _string_literals(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return [
        (node.lineno, node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings
    ]


def test_no_task_name_literal_outside_the_tasks_package():
    names = set(registry.TASKS)
    found = [
        f"{path.relative_to(ROOT)}:{line}: {value!r}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if PACKAGE / "tasks" not in path.parents
        for line, value in _string_literals(path)
        if value in names
    ]
    assert found == []


@pytest.mark.parametrize("task", sorted(registry.TASKS))
def test_the_example_paper_weights_file_equals_the_packaged_paper_weights(task):
    cls = registry.get_task_class(task)
    example = ROOT / "examples" / "weights" / f"{task}_paper.toml"
    assert load_cost_config(example, cls.default_cost).weights == cls.paper_weights()


def test_a_subclass_task_file_states_only_what_differs_from_its_parent():
    # flipping_arm.toml gives no targets and no horizon: the hand alone's hold
    assert FlippingArmTask.target_default("target_height") == FlippingTask.target_default("target_height") == 0.18
    assert FlippingArmTask.planner_defaults.horizon == FlippingTask.planner_defaults.horizon == 50
    assert (FlippingArmTask.flat_pose == FlippingTask.flat_pose).all()
    assert FlippingArmTask.planner_defaults.order == 2 != FlippingTask.planner_defaults.order


def _load_example(monkeypatch: pytest.MonkeyPatch) -> type[Task]:
    monkeypatch.setattr(registry, "TASKS", dict(registry.TASKS))  # the registration stays in this test
    spec = importlib.util.spec_from_file_location("hold_still_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.HoldStillTask


def test_the_docs_example_task_registers_and_runs_a_one_second_episode(monkeypatch):
    from dexmpc.runtime.episode import run_task
    from dexmpc.runtime.spec import RunSpec
    from dexmpc.tuning.score import task_score

    cls = _load_example(monkeypatch)
    assert registry.get_task_class("hold_still") is cls
    result, _ = run_task(RunSpec("hold_still", duration=1.0, seed=0, nthread=1))
    assert tuple(result["metrics"]) == cls.metric_names
    assert result["config"]["cost"]["weights"]["hold_ball"] == 30.0  # from hold_still.toml
    assert task_score("hold_still", result["metrics"]) == cls.score(result["metrics"])


def test_registering_a_taken_name_is_refused(monkeypatch):
    _load_example(monkeypatch)

    class Impostor(FlippingTask):
        name = "hold_still"

    with pytest.raises(TaskError, match="already registered"):
        registry.register_task(Impostor)


def test_the_docs_show_the_example_files_as_they_are():
    doc = (ROOT / "docs" / "extending.md").read_text()
    blocks = re.findall(r"```(?:python|toml)\n(.*?)```", doc, flags=re.S)
    assert EXAMPLE.read_text() in blocks
    assert EXAMPLE.with_suffix(".toml").read_text() in blocks
