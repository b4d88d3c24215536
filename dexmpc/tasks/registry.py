"""The one place that maps task names to task classes.

Add a task by importing its class here and adding it to TASKS (or, from outside the package, with
`register_task`); see docs/extending.md. `make_task` passes keyword options
through to the class's constructor, rejecting (with a one-line TaskError) options it does not take.
"""

from __future__ import annotations

import inspect

from dexmpc.cost.weights import CostConfig
from dexmpc.models.scene import Scene
from dexmpc.tasks.base import Task, TaskError
from dexmpc.tasks.catching import CatchingTask
from dexmpc.tasks.flipping import FlippingArmTask, FlippingTask
from dexmpc.tasks.rolling import RollingTask

TASKS: dict[str, type[Task]] = {
    "rolling": RollingTask,
    "flipping": FlippingTask,
    "flipping_arm": FlippingArmTask,
    "catching": CatchingTask,
}

# The task and options that `dexmpc bench` times (and whose lock-step run is the determinism check).
REFERENCE_TASK: tuple[str, dict[str, object]] = ("rolling", {"axis": "-y"})


def register_task(cls: type[Task]) -> type[Task]:
    """Add a task class under its `name` (usable as a decorator); TaskError if the name is taken
    by another class or empty."""
    if not cls.name:
        raise TaskError(f"task class {cls.__name__} has no name")
    if TASKS.get(cls.name, cls) is not cls:
        raise TaskError(f"task name {cls.name!r} is already registered")
    TASKS[cls.name] = cls
    return cls


def registered_tasks() -> list[str]:
    """The task names in the order they were registered (the order eval runs and reports them)."""
    return list(TASKS)


def task_names() -> list[str]:
    return sorted(TASKS)


def get_task_class(name: str) -> type[Task]:
    """The class registered under `name`; TaskError listing the valid names otherwise."""
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        raise TaskError(f"unknown task {name!r}; choose from {', '.join(task_names())}") from None


def task_options(name: str) -> list[str]:
    """The keyword options the task's constructor takes besides scene and cost."""
    params = inspect.signature(get_task_class(name).__init__).parameters
    return [p for p in params if p not in ("self", "scene", "cost")]


def make_task(name: str, scene: Scene, cost: CostConfig | None = None, **options: object) -> Task:
    """Build the task `name` on `scene` with `cost` (None: the task's defaults) and its options."""
    cls = get_task_class(name)
    accepted = task_options(name)
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        valid = ", ".join(accepted) or "none"
        raise TaskError(f"task {name!r} does not take option(s) {', '.join(unknown)} (valid: {valid})")
    return cls(scene, cost, **options)
