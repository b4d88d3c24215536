"""Which of a study's trials count as finished evaluations: shared by the search driver (resume,
progress, summary) and its reports, so neither has to import the other.

Optuna is imported inside the functions that need its TrialState: it is an optional dependency
(the ``search`` extra) and this module is imported by the package's other modules.
"""

from __future__ import annotations

from typing import Any


def params_key(params: dict, names: list[str]) -> tuple | None:
    """The weights of `params` in `names`' order, to compare evaluations; None if any is missing."""
    try:
        return tuple(float(params[n]) for n in names)
    except (KeyError, TypeError, ValueError):
        return None


def is_interrupted(trial: Any) -> bool:
    """Marked interrupted: the search stopped before this evaluation finished."""
    return bool(trial.user_attrs.get("interrupted"))


def superseded_numbers(trials: list) -> set[int]:
    """Numbers of failed trials whose weights were queued again (resume, --retry-failed)."""
    return {int(t.user_attrs["requeued_from"]) for t in trials if "requeued_from" in t.user_attrs}


def counts_as_finished(t: Any, superseded: set[int]) -> bool:
    """COMPLETE, or FAIL for real (not interrupted, not skipped, not queued again since)."""
    from optuna.trial import TrialState

    if t.state == TrialState.COMPLETE:
        return True
    return (
        t.state == TrialState.FAIL
        and not is_interrupted(t)
        and not t.user_attrs.get("skipped")
        and t.number not in superseded
    )


def finished_trials(study: Any) -> list:
    """COMPLETE trials and FAIL trials that really failed (not interrupted, not queued again since)."""
    trials = study.get_trials(deepcopy=False)
    superseded = superseded_numbers(trials)
    return [t for t in trials if counts_as_finished(t, superseded)]
