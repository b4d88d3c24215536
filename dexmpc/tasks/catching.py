"""Ball catching: a ball thrown toward the palm is caught and held.

Throws come from a documented, seeded distribution (see `ThrowDistribution`): each is a ballistic
flight that lands on the palm's optimal point (plus a small offset), launched from above and in
front of the hand. A throw succeeds when, `HOLD_TIME` after the ball first touches the hand, the
ball is still in the hand (not dropped, within `IN_HAND_RADIUS` of the palm's optimal point) and
nearly at rest relative to the palm. The paper did this only on
hardware (24 of 36 throws, 67 %).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from dexmpc.cost.weights import CostConfig
from dexmpc.models.scene import Scene
from dexmpc.tasks.base import (
    DEFAULTS_DIR,
    EpisodeLog,
    EvalEpisode,
    Task,
    TaskError,
    format_number,
    metric_value,
)

GRAVITY = 9.81
HOLD_TIME = 2.0  # s after first contact
MAX_FLIGHT = 1.5  # s without touching the hand: a miss
IN_HAND_RADIUS = 0.06  # m from the palm's optimal point
AT_REST_SPEED = 0.1  # m/s relative to the palm

@dataclass(frozen=True)
class ThrowDistribution:
    """Where throws come from, in the hand frame, relative to their landing point.

    Landing point: the palm's optimal point + uniform offset in [-landing_spread, landing_spread]
    along x and y. Launch point: at `distance` from the landing point, in a direction `elevation`
    above the palm plane and `azimuth` off the fingertip direction (+x) about the palm normal.
    Flight time to the landing point: `flight_time`. All uniform; the launch velocity follows from
    the ballistic equation under world gravity.
    """

    distance: tuple[float, float] = (0.25, 0.45)  # m
    elevation_deg: tuple[float, float] = (40.0, 70.0)
    azimuth_deg: tuple[float, float] = (-30.0, 30.0)
    flight_time: tuple[float, float] = (0.30, 0.50)  # s
    landing_spread: float = 0.01  # m


@dataclass(frozen=True)
class Throw:
    position: np.ndarray  # world launch position
    velocity: np.ndarray  # world launch velocity
    landing: np.ndarray  # world landing point
    flight_time: float


def sample_throw(scene: Scene, rng: np.random.Generator, dist: ThrowDistribution | None = None) -> Throw:
    dist = dist or ThrowDistribution()
    rot = scene.hand_to_world
    landing_hand = np.array([*rng.uniform(-dist.landing_spread, dist.landing_spread, 2), 0.0])
    landing = scene.ball_rest_pos + rot @ landing_hand
    d = rng.uniform(*dist.distance)
    el = math.radians(rng.uniform(*dist.elevation_deg))
    az = math.radians(rng.uniform(*dist.azimuth_deg))
    offset_hand = d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    start = landing + rot @ offset_hand
    t = rng.uniform(*dist.flight_time)
    g = np.array([0.0, 0.0, -GRAVITY])
    velocity = (landing - start - 0.5 * g * t * t) / t
    return Throw(start, velocity, landing, t)


class CatchingTask(Task):
    name = "catching"
    defaults_file = DEFAULTS_DIR / "catching.toml"
    handles_drops = False  # a missed throw ends that throw; the task launches the next
    needs_scenario = True  # the throws
    scenario_actions = ("throw",)  # a new ball now, the one in flight not scored
    drop_distance = None
    metric_names = ("catch_success_rate", "throws", "catches", "duration_s")
    score_formula = "catch_success_rate"  # caught / throws, in [0, 1]
    score_metrics = ("catch_success_rate",)
    prompt_notes = "catching.md"

    def __init__(
        self,
        scene: Scene,
        cost: CostConfig | None = None,
        throws: int = 100,
        in_hand_point: Sequence[float] | None = None,
        hold_pose: Mapping[str, float] | None = None,
    ) -> None:
        super().__init__(scene, cost, in_hand_point, hold_pose)
        if not isinstance(throws, int) or throws < 1:
            raise TaskError(f"throws must be a positive integer (got {throws!r})")
        self.throws = throws
        self.distribution = ThrowDistribution()
        self.results: list[bool] = []
        self.throw_log: list[dict] = []
        self._launched_at = 0.0
        self._contact_at: float | None = None
        self._current: Throw | None = None

    @classmethod
    def eval_episodes(cls, eval_options: Mapping[str, object]) -> list[EvalEpisode]:
        return [EvalEpisode(cls.name, {"throws": int(eval_options.get("throws", 100))})]  # type: ignore[call-overload]

    @classmethod
    def until_done_text(cls, eval_options: Mapping[str, object]) -> str | None:
        return f"until all {eval_options.get('throws', 100)} throws are done"

    @classmethod
    def score(cls, metrics: Mapping[str, object]) -> float:
        return metric_value(metrics, "catch_success_rate")

    @classmethod
    def metrics_text(cls, metrics: Mapping[str, float]) -> str:
        n, k = int(metrics.get("throws", 0)), int(metrics.get("catches", 0))
        rate, low, high = (100 * metrics.get(key, d) for key, d in (("catch_success_rate", math.nan),
                                                                   ("ci95_low", 0.0), ("ci95_high", 1.0)))
        return f"{format_number(rate, 0)} % ({k}/{n}), 95 % CI {format_number(low, 0)}-{format_number(high, 0)} %"

    @property
    def max_duration(self) -> float:
        """Simulated time that always suffices for all throws."""
        return self.throws * (MAX_FLIGHT + HOLD_TIME + 0.1)

    def _launch(self, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> None:
        throw = sample_throw(scene, rng, self.distribution)
        data.qpos[scene.ball_qpos] = np.concatenate([throw.position, [1.0, 0.0, 0.0, 0.0]])
        data.qvel[scene.ball_qvel] = np.concatenate([throw.velocity, np.zeros(3)])
        self._current = throw
        self._launched_at = float(data.time)
        self._contact_at = None

    def on_reset(self, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> None:
        self.results, self.throw_log = [], []
        self._launch(scene, data, rng)

    @staticmethod
    def _touching_hand(scene: Scene, data: mujoco.MjData) -> bool:
        ball, floor = scene.model.geom("ball").id, scene.model.geom("floor").id
        for i in range(data.ncon):
            g1, g2 = data.contact.geom1[i], data.contact.geom2[i]
            if ball in (g1, g2) and floor not in (g1, g2):
                return True
        return False

    @staticmethod
    def _held(scene: Scene, sensordata: np.ndarray) -> bool:
        """Within IN_HAND_RADIUS of the palm's optimal point and slower than AT_REST_SPEED. How low
        it lies is the drop rule's (Task.is_dropped, decided first): a palm that slopes, as the
        authors' does, cradles the ball lower than the plane through its optimal point."""
        rel = scene.sensor(sensordata, "ball_pos")
        speed = np.linalg.norm(scene.sensor(sensordata, "ball_linvel"))
        return bool(np.linalg.norm(rel) < IN_HAND_RADIUS and speed < AT_REST_SPEED)

    def after_control_step(self, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> str:
        """Score the throw in flight on the plant's true state (`scene` is the plant's) and, when it
        is decided, re-pose the hand and throw the next ball."""
        now = float(data.time)
        sensordata = data.sensordata
        if self._contact_at is None and self._touching_hand(scene, data):
            self._contact_at = now
        outcome: bool | None = None
        dropped = self.is_dropped(sensordata, scene)
        if self._contact_at is None:
            if now - self._launched_at > MAX_FLIGHT or dropped:
                outcome, reason = False, "missed"
        elif dropped:
            outcome, reason = False, "dropped"
        elif now - self._contact_at >= HOLD_TIME:
            outcome = self._held(scene, sensordata)
            reason = "held" if outcome else "not at rest in the hand"
        if outcome is None:
            return "continue"
        assert self._current is not None
        rel = scene.sensor(sensordata, "ball_pos")
        self.results.append(outcome)
        self.throw_log.append(
            {
                "success": outcome,
                "outcome": reason,
                "launched_at_s": self._launched_at,
                "decided_after_s": now - self._launched_at,
                "contact_after_s": None if self._contact_at is None else self._contact_at - self._launched_at,
                "launch_speed_m_s": float(np.linalg.norm(self._current.velocity)),
                "flight_time_s": self._current.flight_time,
                "touched": self._contact_at is not None,
                "final_position_m": [float(x) for x in rel],  # hand frame, from the palm's optimal point
                "final_distance_m": float(np.linalg.norm(rel)),
                "final_height_m": float(rel[2]),
                "final_speed_m_s": float(np.linalg.norm(scene.sensor(sensordata, "ball_linvel"))),
            }
        )
        if len(self.results) >= self.throws:
            return "stop"
        # next throw: hand back to its pose, a new ball in flight
        scene.set_hand_pose(data, self.initial_ctrl())
        data.qvel[:] = 0.0
        self._launch(scene, data, rng)
        return "reset"

    def scenario_action(self, name: str, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> str:
        """"throw": the next ball thrown now at the hand as it is; the throw in flight is not scored."""
        if name != "throw":
            return super().scenario_action(name, scene, data, rng)
        self._launch(scene, data, rng)
        return "reset"

    def events(self) -> list[dict]:
        """One dict per decided throw: success, outcome ("held", "missed": never touched the hand,
        "dropped", "not at rest in the hand"), times, launch speed, where the ball ended."""
        return [dict(throw) for throw in self.throw_log]

    def metrics(self, log: EpisodeLog, duration: float) -> dict[str, float]:
        n = len(self.results)
        k = int(sum(self.results))
        low, high = wilson_interval(k, n)
        return {
            "catch_success_rate": k / n if n else 0.0,
            "throws": float(n),
            "catches": float(k),
            "ci95_low": low,
            "ci95_high": high,
            "duration_s": float(duration),
        }

    def describe(self) -> dict:
        return {
            **super().describe(),
            "throws": self.throws,
            "hold_time_s": HOLD_TIME,
            "distribution": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.distribution).items()},
        }


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)
