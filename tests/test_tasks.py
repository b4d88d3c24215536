"""The tasks: flip counting on synthetic trajectories, drop logic, the throw generator, the Wilson
interval, a short closed loop of every task and the `run` command's task flags."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest

from dexmpc.cli.main import main
from dexmpc.models.p0_params import HandParams
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.runtime.episode import run_task
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks import catching
from dexmpc.tasks.base import SETTLE_S, TaskError, settled_point
from dexmpc.tasks.catching import GRAVITY, CatchingTask, ThrowDistribution, sample_throw, wilson_interval
from dexmpc.tasks.flip_metrics import LAND_HEIGHT, LEAVE_HEIGHT, count_flips, flip_metrics
from dexmpc.tasks.flipping import FlippingArmTask, FlippingTask
from dexmpc.tasks.rolling import RollingTask

HAS_ARM = "arm" in SceneOptions.__dataclass_fields__
needs_arm = pytest.mark.skipif(
    not HAS_ARM, reason="the arm scene is not there yet: SceneOptions has no `arm` field (flipping_arm cannot build)"
)
DT = 1e-3  # s between samples of the synthetic trajectories


# --- flip counting ----------------------------------------------------------------------------


def trajectory(*segments: tuple[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """Heights above the resting point: ("rest", seconds) on the palm, ("flip", apex) a ballistic
    flight from the palm up to `apex` and back."""
    heights: list[np.ndarray] = []
    for kind, value in segments:
        if kind == "rest":
            heights.append(np.zeros(round(value / DT)))
        else:
            v0 = math.sqrt(2 * GRAVITY * value)
            t = np.arange(math.ceil(2 * v0 / GRAVITY / DT) + 1) * DT
            heights.append(np.clip(v0 * t - 0.5 * GRAVITY * t * t, 0.0, None))
    h = np.concatenate(heights)
    return np.arange(len(h)) * DT, h


def apex_time(times: np.ndarray, heights: np.ndarray, nth: int) -> float:
    """The time of the nth (0-based) flight's apex."""
    airborne = heights > LEAVE_HEIGHT
    starts = np.flatnonzero(airborne[1:] & ~airborne[:-1]) + 1
    ends = np.flatnonzero(~airborne[1:] & airborne[:-1]) + 1
    start, end = starts[nth], ends[nth]
    return float(times[start + np.argmax(heights[start:end])])


def test_two_clean_flips():
    t, h = trajectory(("rest", 0.2), ("flip", 0.10), ("rest", 0.3), ("flip", 0.14), ("rest", 0.2))
    counted = count_flips(t, h)
    assert counted.count == 2
    assert counted.apexes == pytest.approx([0.10, 0.14], abs=1e-5)  # sampled apex within g dt^2 / 8
    assert np.mean(counted.apexes) == pytest.approx(0.12, abs=1e-5)
    assert counted.restoring_apexes == [] and counted.aborted == 0
    metrics = flip_metrics(t, h, [], duration=60.0)
    assert metrics["flip_height_m"] == pytest.approx(0.12, abs=1e-5)
    assert metrics["flip_height_max_m"] == pytest.approx(0.14, abs=1e-5)
    assert metrics["flips"] == 2.0


def test_flight_interrupted_by_a_drop_is_not_counted():
    t, h = trajectory(("rest", 0.2), ("flip", 0.12), ("rest", 0.3))
    drop = apex_time(t, h, 0)  # the ball is lost at its apex and re-placed on the palm
    h = np.where(t >= drop, 0.0, h)
    counted = count_flips(t, h, [drop])
    assert counted.count == 0
    assert counted.aborted == 1
    assert counted.restoring_apexes == []


def test_resume_rule_after_a_drop():
    t, h = trajectory(
        ("rest", 0.2),
        ("flip", 0.10),
        ("rest", 0.4),  # the drop happens here
        ("flip", 0.11),  # restores the sequence: not counted
        ("rest", 0.2),
        ("flip", 0.12),
        ("rest", 0.2),
        ("flip", 0.13),
        ("rest", 0.2),
    )
    first_landing = apex_time(t, h, 0) + math.sqrt(2 * 0.10 / GRAVITY)
    drop = first_landing + 0.2
    counted = count_flips(t, h, [drop])
    assert counted.apexes == pytest.approx([0.10, 0.12, 0.13], abs=1e-5)
    assert counted.restoring_apexes == pytest.approx([0.11], abs=1e-5)
    assert counted.aborted == 0


def test_flips_per_minute_arithmetic():
    t, h = trajectory(("rest", 0.2), ("flip", 0.10), ("rest", 0.4), ("flip", 0.11), ("rest", 0.2), ("flip", 0.12))
    t, h = np.append(t, t[-1] + DT), np.append(h, 0.0)
    drop = apex_time(t, h, 0) + math.sqrt(2 * 0.10 / GRAVITY) + 0.2  # between flips 1 and 2
    metrics = flip_metrics(t, h, [drop], duration=30.0)
    # counted: flips 1 and 3 (flip 2 restores the sequence); over half a minute
    assert metrics["flips"] == 2.0
    assert metrics["flips_per_minute"] == pytest.approx(2 / 0.5)
    assert metrics["drops"] == 1.0
    assert metrics["drops_per_minute"] == pytest.approx(1 / 0.5)
    assert metrics["flip_height_m"] == pytest.approx(0.11, abs=1e-5)
    assert metrics["duration_s"] == 30.0


def test_bounce_below_leave_height_is_not_a_flip():
    assert LAND_HEIGHT < 0.015 < LEAVE_HEIGHT
    t, h = trajectory(("rest", 0.2), ("flip", 0.015), ("rest", 0.2), ("flip", 0.019), ("rest", 0.2))
    counted = count_flips(t, h)
    assert counted.count == 0 and counted.restoring_apexes == [] and counted.aborted == 0


# --- drop logic -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene():
    return build_scene()


@pytest.fixture(scope="module")
def arm_scene():
    if not HAS_ARM:
        pytest.skip("the arm scene is not there yet: SceneOptions has no `arm` field")
    return build_scene(SceneOptions(arm=True))


def ball_at(scene, rel_hand) -> np.ndarray:
    """The plant's sensors with the ball at `rel_hand` (hand frame) from the palm's optimal point."""
    data = mujoco.MjData(scene.model)
    scene.reset(data)
    pos = scene.ball_rest_pos + scene.hand_to_world @ np.asarray(rel_hand, dtype=float)
    data.qpos[scene.ball_qpos] = np.concatenate([pos, [1.0, 0.0, 0.0, 0.0]])
    mujoco.mj_forward(scene.model, data)
    sensors = data.sensordata.copy()
    assert scene.sensor(sensors, "ball_pos") == pytest.approx(rel_hand, abs=1e-6)
    return sensors


def tasks_on(scene, arm_scene_or_none):
    tasks = {
        "rolling": RollingTask(scene),
        "flipping": FlippingTask(scene),
        "catching": CatchingTask(scene, throws=1),
    }
    if arm_scene_or_none is not None:
        tasks["flipping_arm"] = FlippingArmTask(arm_scene_or_none)
    return tasks


@pytest.fixture(scope="module")
def all_tasks(scene):
    arm = build_scene(SceneOptions(arm=True)) if HAS_ARM else None
    return tasks_on(scene, arm)


def test_drop_distance_per_task():
    assert RollingTask.drop_distance == pytest.approx(0.12)
    assert FlippingTask.drop_distance is None and FlippingArmTask.drop_distance is None
    assert CatchingTask.drop_distance is None


def test_ball_high_above_the_palm_is_a_drop_only_for_rolling(all_tasks):
    for name, task in all_tasks.items():
        high = ball_at(task.scene, [0.0, 0.0, 0.15])  # 15 cm: a flip's apex, beyond rolling's 12 cm
        assert task.is_dropped(high) is (name == "rolling"), name
        assert task.is_dropped(ball_at(task.scene, [0.0, 0.0, 0.0])) is False, name


def test_ball_below_the_palm_plane_is_a_drop_for_all(all_tasks):
    for name, task in all_tasks.items():
        r = task.scene.options.ball_radius
        assert task.is_dropped(ball_at(task.scene, [0.0, 0.0, -(r + 0.005)])) is True, name
        assert task.is_dropped(ball_at(task.scene, [0.0, 0.0, -(r - 0.005)])) is False, name


def test_a_drop_event_names_the_edge_the_ball_left_over(scene):
    task = RollingTask(scene)
    low = -(scene.options.ball_radius + 0.01)
    edges = {
        (0.08, 0.02): "fingertips",
        (-0.08, 0.02): "wrist",
        (0.02, 0.08): "pinky side",
        (0.02, -0.08): "thumb side",
    }
    for (x, y), edge in edges.items():
        event = task.drop_event(ball_at(scene, [x, y, low]), 1.5)
        assert (event["edge"], event["reason"], event["time_s"]) == (edge, "below the palm", 1.5), (x, y)


def test_no_drop_event_while_the_ball_is_in_the_hand(scene):
    assert RollingTask(scene).drop_event(ball_at(scene, [0.0, 0.0, 0.0]), 1.0) is None


def test_a_ball_too_far_above_the_palm_is_dropped_as_far(scene):
    assert RollingTask(scene).drop_reason(ball_at(scene, [0.0, 0.0, 0.15])) == "far from the palm"


def test_a_ball_cradled_low_toward_the_fingers_is_held(scene):
    """Where the authors' palm, sloping toward the fingers, holds a still ball: 45 mm out, 25 mm
    below the plane through the optimal point (the old rule, half a radius, failed it)."""
    assert CatchingTask._held(scene, ball_at(scene, [0.045, 0.0, -0.025]))


def test_a_ball_farther_than_the_in_hand_radius_is_not_held(scene):
    assert not CatchingTask._held(scene, ball_at(scene, [0.065, 0.0, 0.0]))


def test_a_moving_ball_is_not_held(scene):
    sensors = ball_at(scene, [0.0, 0.0, 0.0])
    data = mujoco.MjData(scene.model)
    scene.reset(data)
    data.qpos[scene.ball_qpos] = np.concatenate([scene.ball_rest_pos, [1.0, 0.0, 0.0, 0.0]])
    data.qvel[scene.ball_qvel] = [0.2, 0.0, 0.0, 0.0, 0.0, 0.0]
    mujoco.mj_forward(scene.model, data)
    assert CatchingTask._held(scene, sensors) and not CatchingTask._held(scene, data.sensordata)


@needs_arm
def test_flipping_arm_scene_has_the_arm(arm_scene):
    task = FlippingArmTask(arm_scene)
    assert task.scene.options.arm is True
    assert len(task.initial_ctrl()) == arm_scene.nu > 11


# --- throws -----------------------------------------------------------------------------------


def test_throw_distribution_statistics(scene):
    dist = ThrowDistribution()
    rng = np.random.default_rng(1234)
    rot = scene.hand_to_world
    g = np.array([0.0, 0.0, -GRAVITY])
    rows = []
    for _ in range(2000):
        throw = sample_throw(scene, rng, dist)
        t = throw.flight_time
        # the ballistic flight passes through its landing point at t = flight_time
        arrival = throw.position + throw.velocity * t + 0.5 * g * t * t
        np.testing.assert_allclose(arrival, throw.landing, rtol=0, atol=1e-9)
        landing_hand = rot.T @ (throw.landing - scene.ball_rest_pos)
        offset = rot.T @ (throw.position - throw.landing)
        d = float(np.linalg.norm(offset))
        rows.append(
            (
                d,
                math.degrees(math.asin(offset[2] / d)),
                math.degrees(math.atan2(offset[1], offset[0])),
                t,
                *landing_hand,
            )
        )
    d, el, az, ft, lx, ly, lz = np.array(rows).T
    for values, (low, high) in (
        (d, dist.distance),
        (el, dist.elevation_deg),
        (az, dist.azimuth_deg),
        (ft, dist.flight_time),
    ):
        assert values.min() >= low - 1e-9 and values.max() <= high + 1e-9
        # uniform: the mean's standard error is (high - low) / sqrt(12 n) = 0.0065 (high - low)
        assert values.mean() == pytest.approx((low + high) / 2, abs=0.03 * (high - low))
        assert values.min() < low + 0.02 * (high - low) and values.max() > high - 0.02 * (high - low)
    assert np.abs(lx).max() <= dist.landing_spread + 1e-12
    assert np.abs(ly).max() <= dist.landing_spread + 1e-12
    assert np.abs(lz).max() < 1e-12  # on the palm plane at the rest point
    assert abs(lx.mean()) < 0.1 * dist.landing_spread and abs(ly.mean()) < 0.1 * dist.landing_spread


def test_throws_are_seeded(scene):
    a = sample_throw(scene, np.random.default_rng(7))
    b = sample_throw(scene, np.random.default_rng(7))
    np.testing.assert_array_equal(a.velocity, b.velocity)
    np.testing.assert_array_equal(a.position, b.position)


def test_a_throw_asked_for_launches_a_new_ball_without_scoring_the_one_in_flight(scene):
    task = CatchingTask(scene, throws=3)
    data = mujoco.MjData(scene.model)
    task.on_reset(scene, data, np.random.default_rng(0))
    first = data.qvel[scene.ball_qvel][:3].copy()
    verdict = task.scenario_action("throw", scene, data, np.random.default_rng(1))
    assert (verdict, task.results) == ("reset", []) and not np.allclose(data.qvel[scene.ball_qvel][:3], first)


def test_a_scenario_action_a_task_lacks_is_one_line(scene):
    with pytest.raises(TaskError, match="rolling has no scenario action 'throw' \\(it has: none\\)"):
        RollingTask(scene).scenario_action("throw", scene, mujoco.MjData(scene.model), np.random.default_rng(0))


def test_wilson_interval_by_hand():
    # 24/36, z = 1.96: p = 2/3, z^2 = 3.8416, denom = 1 + 3.8416/36 = 1.106711;
    # centre = (0.666667 + 3.8416/72) / denom = 0.720022 / 1.106711 = 0.650596;
    # half = 1.96 sqrt(p(1-p)/36 + 3.8416/(4 * 36^2)) / denom = 1.96 sqrt(0.0061728 + 0.0007410) / denom
    #      = 1.96 * 0.083150 / 1.106711 = 0.147259  ->  (0.503337, 0.797856)
    low, high = wilson_interval(24, 36)
    assert low == pytest.approx(0.503337, abs=1e-5)
    assert high == pytest.approx(0.797856, abs=1e-5)
    # 0/10: centre = half = (3.8416/20) / (1 + 3.8416/10) = 0.19208 / 1.38416 = 0.138770 -> (0, 0.277540)
    low, high = wilson_interval(0, 10)
    assert low == pytest.approx(0.0, abs=1e-12) and high == pytest.approx(0.277540, abs=1e-5)
    # 10/10 mirrors 0/10
    low, high = wilson_interval(10, 10)
    assert low == pytest.approx(1 - 0.277540, abs=1e-5) and high == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)


# --- every task in closed loop ----------------------------------------------------------------

TASK_CASES = [
    pytest.param("rolling", {}, {"rotational_velocity_rad_s", "drops_per_minute"}, id="rolling"),
    pytest.param("flipping", {}, {"flip_height_m", "flips_per_minute", "drops_per_minute"}, id="flipping"),
    pytest.param(
        "flipping_arm",
        {},
        {"flip_height_m", "flips_per_minute", "drops_per_minute"},
        id="flipping_arm",
        marks=needs_arm,
    ),
    pytest.param("catching", {"throws": 1}, {"catch_success_rate", "throws", "ci95_low", "ci95_high"}, id="catching"),
]


@pytest.mark.parametrize(("task", "options", "keys"), TASK_CASES)
def test_short_closed_loop(task, options, keys):
    result, log = run_task(RunSpec(task, axis=None, duration=0.3, seed=0, nthread=1, task_options=options or {}))
    json.dumps(result, allow_nan=False)
    assert keys <= set(result["metrics"])
    assert result["metrics"]["duration_s"] == pytest.approx(0.3)
    assert len(log.times) == 9
    assert result["timing"]["planner_iterations"] == 9 * result["config"]["planner"]["iterations"]
    assert all(np.all(np.isfinite(s)) for s in log.sensordata)


def test_catching_runs_until_its_throws_are_done(monkeypatch):
    monkeypatch.setattr(CatchingTask, "max_duration", property(lambda self: 0.2))
    result, log = run_task(RunSpec("catching", axis=None, duration=None, seed=0, nthread=1, task_options={"throws": 2}))
    assert result["config"]["duration_s"] == pytest.approx(0.2)
    assert result["config"]["task_options"]["throws"] == 2
    assert len(log.times) == 6 and result["timing"]["planner_iterations"] == 6


def test_a_catching_runs_json_says_how_each_throw_ended(monkeypatch):
    monkeypatch.setattr(catching, "MAX_FLIGHT", 0.05)  # the ball is still in the air: a miss
    result, _ = run_task(RunSpec("catching", axis=None, duration=None, seed=0, nthread=1, task_options={"throws": 1}))
    assert [(e["success"], e["outcome"], e["touched"]) for e in result["events"]] == [(False, "missed", False)]


def test_a_task_that_stops_early_reports_the_time_it_ran(monkeypatch):
    calls = [0]

    def stop_after_three(self, scene, data, rng):
        calls[0] += 1
        return "stop" if calls[0] >= 3 else "continue"

    monkeypatch.setattr(CatchingTask, "after_control_step", stop_after_three)
    result, log = run_task(RunSpec("catching", axis=None, duration=1.0, seed=0, nthread=1, task_options={"throws": 1}))
    assert len(log.times) == 3
    assert result["simulated_s"] == pytest.approx(0.1)
    assert result["metrics"]["duration_s"] == pytest.approx(0.1)
    assert result["timing"]["planner_iterations"] == 3
    assert result["timing"]["realtime_factor"] == pytest.approx(0.1 / result["timing"]["wall_time_s"])


# --- `dexmpc run` task flags ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["run", "flipping", "--axis", "x"], "--axis applies only to rolling"),
        (["run", "catching", "--axis", "-y"], "--axis applies only to rolling"),
        (["run", "rolling", "--throws", "3"], "--throws applies only to catching"),
        (["run", "catching", "--target-height", "0.1"], "--target-height applies only to flipping and flipping_arm"),
        (["run", "catching", "--throws", "0"], "--throws"),
        (["run", "flipping", "--target-height", "-0.1"], "--target-height"),
        (["run", "flipping", "--target-height", "nan"], "--target-height"),
        (["run", "flipping", "--in-hand-point", "-0.02,0"], "--in-hand-point"),
        (["run", "rolling", "--in-hand-point", "0,nan,0"], "--in-hand-point"),
        (["run", "catching", "--in-hand-point", "a,b,c"], "--in-hand-point"),
        (["run", "rolling", "--in-hand-point", "rest"], "--in-hand-point"),
        (["run", "rolling", "--hold-pose", "thumb_cmc"], "--hold-pose"),
        (["run", "rolling", "--hold-pose", "thumb_cmc=inf"], "--hold-pose"),
        (["run", "rolling", "--hold-pose", "thumb=0.6", "--duration", "0.05"], "unknown actuator 'thumb'"),
    ],
)
def test_run_task_flag_errors(argv, fragment, capsys):
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dexmpc: error: ") and fragment in lines[0], lines


def test_run_flipping_with_target_height(tmp_path, capsys):
    out = tmp_path / "flip.json"
    argv = ["run", "flipping", "--duration", "0.2", "--target-height", "0.1", "--nthread", "1", "--json", str(out)]
    assert main(argv) == 0
    result = json.loads(out.read_text())
    assert result["config"]["task_options"]["target_height_m"] == 0.1
    printed = capsys.readouterr().out
    for key in ("flip_height_m", "flips_per_minute", "drops_per_minute"):
        assert key in printed


@pytest.mark.parametrize(
    ("task", "value", "expected"),
    [
        ("flipping", None, [-0.02, 0.0, 0.0]),  # the task's wristward point
        ("flipping", "-0.01,0,0", [-0.01, 0.0, 0.0]),  # a dashed value after the flag
        ("rolling", None, [0.0, 0.0, 0.0]),
        ("catching", "0,0.005,0", [0.0, 0.005, 0.0]),
    ],
)
def test_in_hand_point_flag_sets_the_tasks_target(task, value, expected, tmp_path):
    out = tmp_path / "out.json"
    argv = ["run", task, "--duration", "0.05", "--nthread", "1", "--json", str(out)]
    argv += [] if value is None else ["--in-hand-point", value]
    argv += ["--throws", "1"] if task == "catching" else []
    assert main(argv) == 0
    assert json.loads(out.read_text())["config"]["task_options"]["in_hand_point_m"] == pytest.approx(expected)


def test_settled_in_hand_point_is_where_the_ball_rests_on_the_held_hand():
    tilted = build_scene(SceneOptions(hand_params=HandParams(palm_tilt_deg=20.0)))
    task = RollingTask(tilted, in_hand_point="settled")
    point = task.targets.in_hand_point
    data = mujoco.MjData(tilted.model)
    tilted.reset(data)
    tilted.set_hand_pose(data, task.initial_ctrl())
    for _ in range(round(SETTLE_S / tilted.model.opt.timestep)):
        mujoco.mj_step(tilted.model, data)
    mujoco.mj_forward(tilted.model, data)
    np.testing.assert_array_equal(point, tilted.sensor(data.sensordata, "ball_pos"))
    assert point[0] > 0.01  # down the slope, toward the fingertips


def test_settled_in_hand_point_flag_is_recorded_as_its_point(tmp_path):
    out = tmp_path / "out.json"
    argv = ["run", "rolling", "--duration", "0.05", "--nthread", "1", "--in-hand-point", "settled", "--json", str(out)]
    assert main(argv) == 0
    recorded = json.loads(out.read_text())["config"]["task_options"]["in_hand_point_m"]
    assert recorded == pytest.approx(settled_point(build_scene(), RollingTask(build_scene()).initial_ctrl()).tolist())


def test_settled_in_hand_point_on_the_arm_holds_the_arm_at_home():
    arm = build_scene(SceneOptions(arm=True))
    task = FlippingArmTask(arm, in_hand_point="settled")
    np.testing.assert_array_equal(task.targets.in_hand_point, settled_point(arm, task.initial_ctrl()))


def test_in_hand_point_word_other_than_settled_is_a_task_error(scene):
    with pytest.raises(TaskError, match="settled"):
        RollingTask(scene, in_hand_point="rest")


def test_hold_pose_flag_changes_the_named_actuators_of_the_start_pose(tmp_path):
    out = tmp_path / "out.json"
    argv = ["run", "catching", "--throws", "1", "--duration", "0.05", "--nthread", "1", "--json", str(out)]
    assert main([*argv, "--hold-pose", "thumb_cmc=0.6,pinky_mcp=0.2"]) == 0
    pose = json.loads(out.read_text())["config"]["task_options"]["hold_pose"]
    assert pose == pytest.approx([0.6, 0.0, 0.3, 0.4, 0.6, 0.4, 0.6, 0.4, 0.6, 0.2, 0.6])


def test_in_hand_cost_is_zero_at_the_chosen_point_only(scene):
    point = (0.01, -0.005, 0.0)
    task = FlippingTask(scene, in_hand_point=point)
    at_point = task.objective.term_costs(ball_at(scene, point))["in_hand"]
    at_default = task.objective.term_costs(ball_at(scene, FlippingTask.in_hand_point))["in_hand"]
    assert at_point == pytest.approx(0.0, abs=1e-9)
    assert at_default > 0.0
    with pytest.raises(TaskError, match="in_hand_point must be three finite numbers"):
        FlippingTask(scene, in_hand_point=(0.0, 0.0))


def test_run_catching_defaults_to_its_max_duration(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(CatchingTask, "max_duration", property(lambda self: 0.1 * self.throws))
    out = tmp_path / "catch.json"
    assert main(["run", "catching", "--throws", "2", "--nthread", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["config"]["duration_s"] == pytest.approx(0.2)
    assert result["config"]["task_options"]["throws"] == 2
    printed = capsys.readouterr().out
    for key in ("catch_success_rate", "throws", "ci95_low", "ci95_high"):
        assert key in printed


# --- per-axis rolling defaults ----------------------------------------------------------------


def test_rolling_defaults_per_axis_keep_table_one_where_not_tuned():
    from dexmpc.tasks.rolling import AXES

    tuned_axes = RollingTask.defaults_data()["axis"]
    assert set(tuned_axes) == set(AXES)
    for axis in AXES:
        cost, planner = RollingTask.defaults_for(axis=axis)
        tuned = tuned_axes[axis]
        assert cost.weights.model_dump(include=set(tuned["weights"])) == {
            k: tuple(v) if isinstance(v, list) else v for k, v in tuned["weights"].items()
        }
        assert (planner.sigma, planner.iterations) == (tuned["planner"]["sigma"], tuned["planner"]["iterations"])
        # only weights, sigma and iterations are tuned: norms and Table I's O, S, K, T stay
        assert cost.norms == RollingTask.default_cost.norms
        tuned_fields = {"sigma", "iterations"}
        assert planner.model_dump(exclude=tuned_fields) == RollingTask.planner_defaults.model_dump(exclude=tuned_fields)
    assert RollingTask.planner_defaults.iterations == 1  # the Table I config plans once per step


def test_a_run_uses_its_axis_defaults_and_a_weights_file_merges_over_them(tmp_path):
    axis = "+x"
    cost, planner = RollingTask.defaults_for(axis=axis)
    weights, sigma = cost.weights, planner.sigma
    assert (weights, sigma) != (RollingTask.default_cost.weights, RollingTask.planner_defaults.sigma)  # tuned
    result, _ = run_task(RunSpec("rolling", axis=axis, duration=0.1, seed=0, nthread=1))
    assert result["config"]["planner"]["sigma"] == sigma
    assert result["config"]["cost"]["weights"]["in_hand"] == list(weights.in_hand)
    path = tmp_path / "w.toml"
    path.write_text("orientation = 3.0\n")
    result, _ = run_task(RunSpec("rolling", axis=axis, duration=0.1, seed=0, nthread=1, weights_path=str(path)))
    assert result["config"]["cost"]["weights"]["orientation"] == 3.0
    assert result["config"]["cost"]["weights"]["in_hand"] == list(weights.in_hand)  # kept from the axis
    assert result["config"]["planner"]["sigma"] == sigma


def test_bad_axis_fails_before_anything_is_built():
    from dexmpc.tasks.base import TaskError

    with pytest.raises(TaskError, match="unknown axis"):
        RollingTask.defaults_for(axis="w")


def test_both_flipping_tasks_aim_their_flat_hand_term_at_the_tray(scene, arm_scene):
    TRAY_POSE = np.asarray(FlippingTask.defaults_data()["targets"]["flat_pose"])
    hand, arm = FlippingTask(scene), FlippingArmTask(arm_scene)
    np.testing.assert_array_equal(hand.targets.flat_pose, TRAY_POSE)
    np.testing.assert_array_equal(arm.targets.flat_pose, TRAY_POSE)
    # the tray bends only the finger MCPs, within their range
    bent = np.flatnonzero(TRAY_POSE)
    names = [scene.model.actuator(int(i)).name for i in bent]
    assert names == [f"{f}_mcp" for f in ("index", "middle", "ring", "pinky")]
    assert np.all(TRAY_POSE[bent] <= scene.ctrl_high[bent])


def test_the_arm_shares_its_planner_noise_among_the_four_fingers_only(arm_scene):
    shared = FlippingArmTask.planner_defaults.shared_noise_actuators
    names = [arm_scene.model.actuator(i).name for i in shared]
    assert sorted(names) == sorted(f"{f}_{j}" for f in ("index", "middle", "ring", "pinky") for j in ("mcp", "pip"))
    assert FlippingTask.planner_defaults.shared_noise_actuators is None  # the hand alone: all of them


def test_flipping_pulls_the_ball_wristward_of_the_palm_point(scene, arm_scene):
    hand, arm = FlippingTask(scene), FlippingArmTask(arm_scene)
    assert hand.targets.in_hand_point[0] < 0  # toward the wrist (hand -x), away from the fingertips
    np.testing.assert_array_equal(hand.targets.in_hand_point[1:], 0.0)
    np.testing.assert_array_equal(arm.targets.in_hand_point, hand.targets.in_hand_point)
    # the task's copy: retargeting one episode leaves the class default alone
    hand.targets.in_hand_point[0] = 0.5
    fresh = FlippingTask(scene)
    assert fresh.targets.in_hand_point[0] < 0
    # the In Hand residual is measured from that point
    data = np.zeros(scene.model.nsensordata)
    data[scene.sensors["ball_pos"]] = fresh.targets.in_hand_point
    assert fresh.objective.term_costs(data)["in_hand"] == 0.0


POSE_0_6 = "[0.6, 0.0, 0.3, 0.4, 0.6, 0.4, 0.6, 0.4, 0.6, 0.4, 0.6]"


def test_a_hold_pose_in_the_task_data_starts_the_hand_there_and_is_hold_balls_target(tmp_path, scene):
    data = tmp_path / "thumb_open.toml"
    data.write_text(f"[targets]\nhold_pose = {POSE_0_6}\n")

    class ThumbOpen(RollingTask):
        name = "rolling_thumb_open"
        defaults_file = data

    task = ThumbOpen(scene)
    assert task.initial_ctrl()[0] == task.targets.hold_pose[0] == 0.6 != RollingTask(scene).initial_ctrl()[0]


def test_a_hold_pose_of_the_wrong_length_is_one_line(tmp_path):
    data = tmp_path / "short.toml"
    data.write_text("[targets]\nhold_pose = [0.6, 0.0]\n")
    with pytest.raises(TaskError, match=r"hold_pose must be 11 finite angles"):

        class Short(RollingTask):
            name = "rolling_short"
            defaults_file = data


@pytest.mark.parametrize("value", ['"soon"', "-0.1", "true", "0.6"])
def test_a_bad_real_time_lookahead_in_the_task_data_is_one_line(tmp_path, value):
    data = tmp_path / "lookahead.toml"
    data.write_text(f"[realtime]\nlookahead = {value}\n")
    expected = r"^rolling_lookahead defaults \[realtime\]: lookahead must be 'auto' or seconds in \[0, 0.5\]"
    with pytest.raises(TaskError, match=expected):

        class Lookahead(RollingTask):
            name = "rolling_lookahead"
            defaults_file = data
