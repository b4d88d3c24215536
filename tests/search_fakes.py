"""Instant stand-ins for a search's evaluation function, in a module of their own so that spawned
worker processes import only this (not the test module, with optuna and the CLI)."""

from __future__ import annotations

import math
import os
import time


def fake_eval(request: dict) -> dict:
    """Deterministic, no simulation: best at orientation = 20, hold_ball = 10 (score 1 - |w - 1|)."""
    w = request["cost"]["weights"]
    omega = 1.0 - abs(math.log10(w["orientation"] / 20.0)) - 0.01 * abs(w["hold_ball"] - 10.0)
    metrics = {"rotational_velocity_rad_s": omega, "drops_per_minute": 0.0}
    score = 1.0 - abs(omega - 1.0)
    return {
        "metrics": metrics,
        "per_seed": [metrics],
        "score": score,
        "wall_s": 0.0,
        "simulated_s": request["duration"],
    }


def crash_on_80(request: dict) -> dict:
    if request["cost"]["weights"]["orientation"] == 80.0:
        os._exit(7)
    return fake_eval(request)


def raise_on_5(request: dict) -> dict:
    if request["cost"]["weights"]["orientation"] == 5.0:
        raise RuntimeError("simulated failure")
    return fake_eval(request)


def sleep_forever(request: dict) -> dict:
    time.sleep(60)
    return {}
