"""Norms, the eight cost terms and weight validation, against values computed by hand."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest

from dexmpc.cost import norms
from dexmpc.cost.objective import Objective
from dexmpc.cost.residuals import Targets, axis_angle_quat, landing_point, quat_difference
from dexmpc.cost.weights import (
    TERM_NAMES,
    ConfigError,
    CostConfig,
    NormChoice,
    Weights,
    cost_config_from_dict,
    load_cost_config,
)
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.tasks.base import HOLD_POSE
from dexmpc.tasks.rolling import RollingTask


@pytest.fixture(scope="module")
def scene():
    return build_scene(SceneOptions())


def _sensors(scene, **values) -> np.ndarray:
    """A sensordata vector of zeros with the named sensor slices filled in."""
    data = np.zeros(scene.model.nsensordata)
    for name, value in values.items():
        data[scene.sensors[name]] = value
    return data


def _objective(scene, targets: Targets | None = None, norms_: dict | None = None, **weights) -> Objective:
    cost = CostConfig(weights=Weights(**weights), norms=norms_ or {})
    return Objective(scene, cost, targets or Targets(hold_pose=HOLD_POSE.copy()))


def _terms(obj: Objective, data: np.ndarray) -> dict[str, float]:
    out = obj.term_costs(data)
    assert set(out) == set(TERM_NAMES)
    assert all(np.shape(v) == () for v in out.values())
    return {k: float(v) for k, v in out.items()}


def _only(terms: dict[str, float], name: str) -> float:
    """The named term's value, checking every other term is exactly zero."""
    others = {k: v for k, v in terms.items() if k != name}
    assert others == dict.fromkeys(others, 0.0), others
    return terms[name]


# ---------------------------------------------------------------- norms


def test_quadratic_norm():
    assert norms.quadratic(np.array([3.0, 4.0])) == 25.0  # 9 + 16, no factor 1/2


def test_l2_norm():
    assert norms.l2(np.array([3.0, 4.0]), 0.0) == pytest.approx(5.0)
    assert norms.l2(np.array([3.0, 4.0]), 12.0) == pytest.approx(1.0)  # sqrt(25 + 144) - 12 = 13 - 12
    assert norms.l2(np.zeros(3), 0.1) == pytest.approx(0.0, abs=1e-15)


def test_smooth_abs_norm():
    # per component sqrt(r^2 + 144) - 12 with r = 5, -9, 16: (13-12) + (15-12) + (20-12) = 12
    assert norms.smooth_abs(np.array([5.0, -9.0, 16.0]), 12.0) == pytest.approx(12.0)


def test_absolute_norm():
    assert norms.absolute(np.array([1.0, -2.0, 3.0])) == 6.0


def test_quartic_norm():
    # (|r|^2 / p^2)^2: r = (0.03, 0.04), |r| = 0.05, p = 0.05 -> 1; p = 0.1 -> (0.0025 / 0.01)^2 = 0.0625
    assert norms.quartic(np.array([0.03, 0.04]), 0.05) == pytest.approx(1.0)
    assert norms.quartic(np.array([0.03, 0.04]), 0.1) == pytest.approx(0.0625)


def test_pseudo_huber_norm():
    # 2 * 144 * (sqrt(1 + 25/144) - 1) = 288 * (13/12 - 1) = 24
    assert norms.pseudo_huber(np.array([3.0, 4.0]), 12.0) == pytest.approx(24.0)
    # |r| << p: ~ |r|^2 = 1e-8
    assert norms.pseudo_huber(np.array([1e-4, 0.0]), 1.0) == pytest.approx(1e-8, rel=1e-6)
    # |r| >> p: ~ 2 p |r| - 2 p^2 = 2 * 0.01 * 1000 - 2e-4 = 19.9998
    assert norms.pseudo_huber(np.array([1000.0, 0.0]), 0.01) == pytest.approx(19.9998, rel=1e-9)


def test_signed_quadratic_norm():
    # 0.5*0.5 + (-0.5)*0.5 + 2*2 = 0.25 - 0.25 + 4
    assert norms.signed_quadratic(np.array([0.5, -0.5, 2.0])) == pytest.approx(4.0)


def test_norms_reduce_the_last_axis_only():
    r = np.ones((2, 3, 4))
    for name, norm in norms.NORMS.items():
        assert norm(r, 0.1).shape == (2, 3), name
    assert set(norms.NORMS) == {"quadratic", "l2", "smooth_abs", "abs", "pseudo_huber", "quartic"}


# ---------------------------------------------------------------- the eight terms


def test_in_hand_per_axis_weights(scene):
    obj = _objective(scene, in_hand=(1000, 1000, 1000))
    # 1000 * (0.01^2 + 0 + 0.02^2) = 1000 * (1e-4 + 4e-4) = 0.5
    terms = _terms(obj, _sensors(scene, ball_pos=[0.01, 0.0, 0.02]))
    assert _only(terms, "in_hand") == pytest.approx(0.5)
    # unequal weights: 100*0.1^2 + 200*0.2^2 + 300*0.3^2 = 1 + 8 + 27 = 36
    obj = _objective(scene, in_hand=(100, 200, 300))
    assert _terms(obj, _sensors(scene, ball_pos=[0.1, 0.2, 0.3]))["in_hand"] == pytest.approx(36.0)


def test_in_hand_per_axis_weights_with_another_norm(scene):
    # abs norm per axis: 1*0.1 + 2*0.2 + 3*0.3 = 0.1 + 0.4 + 0.9 = 1.4
    obj = _objective(scene, norms_={"in_hand": NormChoice(name="abs")}, in_hand=(1, 2, 3))
    assert _terms(obj, _sensors(scene, ball_pos=[-0.1, 0.2, -0.3]))["in_hand"] == pytest.approx(1.4)


def test_in_hand_pulls_toward_the_targets_in_hand_point(scene):
    point = np.array([-0.02, 0.01, 0.0])
    obj = _objective(scene, Targets(hold_pose=HOLD_POSE.copy(), in_hand_point=point), in_hand=(1000, 1000, 1000))
    # the ball at the point costs nothing; at the palm's optimal point 1000 * (0.02^2 + 0.01^2) = 0.5
    assert _only(_terms(obj, _sensors(scene, ball_pos=point)), "in_hand") == pytest.approx(0.0)
    assert _terms(obj, _sensors(scene, ball_pos=[0.0, 0.0, 0.0]))["in_hand"] == pytest.approx(0.5)


def test_orientation_quaternion_distance(scene):
    obj = _objective(scene, orientation=20)
    quarter_turn_z = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    # a 90 degree turn vs the identity target: 20 * (pi/2)^2 = 49.348...
    terms = _terms(obj, _sensors(scene, ball_quat=quarter_turn_z))
    assert _only(terms, "orientation") == pytest.approx(20 * (math.pi / 2) ** 2)
    # on target, and the other cover -q of the same rotation: zero
    assert _terms(obj, _sensors(scene, ball_quat=[1, 0, 0, 0]))["orientation"] == pytest.approx(0.0, abs=1e-20)
    assert _terms(obj, _sensors(scene, ball_quat=[-1, 0, 0, 0]))["orientation"] == pytest.approx(0.0, abs=1e-20)
    # a target 60 degrees about x, ball at identity: 20 * (pi/3)^2
    targets = Targets(ball_quat=axis_angle_quat([1, 0, 0], math.pi / 3), hold_pose=HOLD_POSE.copy())
    obj = _objective(scene, targets, orientation=20)
    assert _terms(obj, _sensors(scene, ball_quat=[1, 0, 0, 0]))["orientation"] == pytest.approx(20 * (math.pi / 3) ** 2)


def test_linear_velocity_positive_weights_are_quadratic(scene):
    obj = _objective(scene, linear_velocity=(10, 10, 10))
    # 10 * (0.1^2 + 0.2^2 + 0.3^2) = 10 * 0.14 = 1.4
    terms = _terms(obj, _sensors(scene, ball_linvel=[0.1, -0.2, 0.3]))
    assert _only(terms, "linear_velocity") == pytest.approx(1.4)


def test_linear_velocity_negative_weight_rewards_upward_velocity(scene):
    obj = _objective(scene, linear_velocity=(0, 0, -120))
    # -120 * 0.5 * |0.5| = -30: moving up is rewarded
    assert _terms(obj, _sensors(scene, ball_linvel=[0, 0, 0.5]))["linear_velocity"] == pytest.approx(-30.0)
    # -120 * (-0.5) * |-0.5| = +30: moving down is penalised
    assert _terms(obj, _sensors(scene, ball_linvel=[0, 0, -0.5]))["linear_velocity"] == pytest.approx(30.0)
    # mixed signs: 10 * 0.1^2 + (-120) * 0.5 * 0.5 = 0.1 - 30 = -29.9 (y has weight 0)
    obj = _objective(scene, linear_velocity=(10, 0, -120))
    terms = _terms(obj, _sensors(scene, ball_linvel=[0.1, 5.0, 0.5]))
    assert terms["linear_velocity"] == pytest.approx(-29.9)


def test_height_abs_norm(scene):
    targets = Targets(height=0.01, hold_pose=HOLD_POSE.copy())
    obj = _objective(scene, targets, height=5)
    # 5 * |0.03 - 0.01| = 0.1; x and y of the ball do not matter
    terms = _terms(obj, _sensors(scene, ball_pos=[0.2, -0.1, 0.03]))
    assert _only(terms, "height") == pytest.approx(0.1)
    # below the target: 5 * |-0.01 - 0.01| = 0.1
    assert _terms(obj, _sensors(scene, ball_pos=[0, 0, -0.01]))["height"] == pytest.approx(0.1)


def test_flat_hand(scene):
    obj = _objective(scene, flat_hand=2)
    # q_i = 0.1 i, flat pose 0: 2 * sum (0.1 i)^2 = 2 * 0.01 * (0 + 1 + 4 + ... + 100) = 2 * 0.01 * 385 = 7.7
    terms = _terms(obj, _sensors(scene, hand_qpos=0.1 * np.arange(11)))
    assert _only(terms, "flat_hand") == pytest.approx(7.7)


def test_hold_ball_against_hold_pose(scene):
    obj = _objective(scene, hold_ball=10)
    assert _terms(obj, _sensors(scene, hand_qpos=HOLD_POSE))["hold_ball"] == pytest.approx(0.0, abs=1e-20)
    q = HOLD_POSE.copy()
    q[0] += 0.1
    q[4] -= 0.2
    # 10 * (0.1^2 + 0.2^2) = 10 * 0.05 = 0.5
    terms = _terms(obj, _sensors(scene, hand_qpos=q))
    assert _only(terms, "hold_ball") == pytest.approx(0.5)
    # the flat-pose target is separate: a zero hand is 10 * sum(HOLD_POSE^2) from the hold pose
    expected = 10 * (1.2**2 + 0.3**2 + 4 * (0.4**2 + 0.6**2))  # = 10 * (1.44 + 0.09 + 2.08) = 36.1
    assert expected == pytest.approx(36.1)
    assert _terms(obj, _sensors(scene))["hold_ball"] == pytest.approx(expected)


def test_faive_actuator_on_joint_velocities(scene):
    obj = _objective(scene, faive_actuator=0.1)
    # 0.1 * 11 * 1^2 = 1.1
    terms = _terms(obj, _sensors(scene, hand_qvel=np.ones(11)))
    assert _only(terms, "faive_actuator") == pytest.approx(1.1)
    # joint positions do not count
    assert _terms(obj, _sensors(scene, hand_qpos=np.ones(11)))["faive_actuator"] == 0.0


def test_panda_actuator_is_zero_without_an_arm(scene):
    assert "arm_qvel" not in scene.sensors
    obj = _objective(scene, panda_actuator=7)
    data = _sensors(scene, hand_qvel=np.ones(11), ball_linvel=[1, 1, 1])
    assert _terms(obj, data)["panda_actuator"] == 0.0


def test_landing_point_of_a_ball_at_rest_is_where_it_lies(scene):
    point = landing_point(np.array([0.01, -0.02, 0.0]), np.zeros(3), scene.gravity_hand)
    assert point == pytest.approx([0.01, -0.02])


def test_landing_point_matches_mujocos_free_flight(scene):
    # a free ball under the tilted hand's gravity, stepped until it is back at z = 0
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><option timestep="0.0001"/><worldbody><body><freejoint/>'
        '<geom size="0.03" contype="0" conaffinity="0"/></body></worldbody></mujoco>'
    )
    model.opt.gravity[:] = scene.gravity_hand
    data = mujoco.MjData(model)
    start, velocity = np.array([0.0, 0.01, 0.02]), np.array([0.4, -0.1, 1.5])
    data.qpos[:3], data.qvel[:3] = start, velocity
    while data.qvel[2] > 0 or data.qpos[2] > 0:
        mujoco.mj_step(model, data)
    predicted = landing_point(start, velocity, scene.gravity_hand)
    assert predicted == pytest.approx(data.qpos[:2], abs=1e-3)  # 1 mm: the steps overshoot z = 0 by under 0.1 ms


def test_landing_costs_where_a_flight_comes_down_from_the_in_hand_point(scene):
    point = np.array([-0.02, 0.0, 0.0])
    obj = _objective(scene, Targets(hold_pose=HOLD_POSE.copy(), in_hand_point=point), landing=3.0)
    pos, vel = np.array([0.0, 0.0, 0.05]), np.array([0.5, 0.2, 1.0])
    offset = landing_point(pos, vel, scene.gravity_hand) - point[:2]
    terms = _terms(obj, _sensors(scene, ball_pos=pos, ball_linvel=vel))
    assert _only(terms, "landing") == pytest.approx(3.0 * float(offset @ offset))


def test_sensor_slices_cover_the_named_blocks(scene):
    # ball_pos 3 + ball_quat 4 + linvel 3 + angvel 3 + world pos 3 + 11 q + 11 qd = 38
    assert scene.model.nsensordata == 38
    assert scene.sensors["hand_qpos"].stop - scene.sensors["hand_qpos"].start == 11
    assert scene.sensors["hand_qvel"].stop - scene.sensors["hand_qvel"].start == 11


def test_paper_weights_sum_of_terms(scene):
    targets = Targets(hold_pose=HOLD_POSE.copy())
    obj = Objective(scene, CostConfig(weights=RollingTask.paper_weights()), targets)
    q = HOLD_POSE.copy()
    q[3] += 0.1
    data = _sensors(
        scene,
        ball_pos=[0.01, 0.0, 0.02],
        ball_quat=[math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)],
        ball_linvel=[0.1, 0.0, 0.0],
        hand_qpos=q,
        hand_qvel=np.full(11, 0.5),
    )
    terms = _terms(obj, data)
    expected = {
        "in_hand": 0.5,  # 1000 * (1e-4 + 4e-4)
        "orientation": 20 * (math.pi / 2) ** 2,
        "linear_velocity": 0.1,  # 10 * 0.1^2
        "height": 0.0,
        "flat_hand": 0.0,
        "hold_ball": 0.1,  # 10 * 0.1^2
        "faive_actuator": 0.275,  # 0.1 * 11 * 0.25
        "panda_actuator": 0.0,
        "landing": 0.0,  # not a paper term
    }
    assert terms == pytest.approx(expected)
    assert float(obj(data[None, None])[0]) == pytest.approx(sum(expected.values()))


def test_objective_sums_over_time(scene):
    obj = _objective(scene, faive_actuator=1.0)
    data = np.zeros((2, 3, scene.model.nsensordata))
    qd = scene.sensors["hand_qvel"]
    data[0, :, qd] = np.array([1.0, 2.0, 3.0])[:, None]  # every joint at v_t
    data[1, 2, qd] = 0.5
    # k=0: 11 * (1 + 4 + 9) = 154;  k=1: 11 * 0.25 = 2.75 (only the last step)
    per_step = obj.term_costs(data)["faive_actuator"]
    assert per_step.shape == (2, 3)
    np.testing.assert_allclose(per_step[0], [11.0, 44.0, 99.0])
    total = obj(data)
    assert total.shape == (2,)
    np.testing.assert_allclose(total, [154.0, 2.75])


def test_quat_difference_matches_mju_subquat():
    rng = np.random.default_rng(0)
    qa = rng.normal(size=(50, 4))
    qb = rng.normal(size=(50, 4))
    qa /= np.linalg.norm(qa, axis=1, keepdims=True)
    qb /= np.linalg.norm(qb, axis=1, keepdims=True)
    batch = quat_difference(qa, qb)
    assert batch.shape == (50, 3)
    for a, b, got in zip(qa, qb, batch, strict=True):
        want = np.zeros(3)
        mujoco.mju_subQuat(want, a, b)
        np.testing.assert_allclose(got, want, atol=1e-12)
    # identical quaternions: zero rotation (the small-angle branch)
    np.testing.assert_allclose(quat_difference(qa[:3], qa[:3]), 0.0, atol=1e-12)


def test_quat_difference_to_one_target_gives_the_general_products_bits():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(6, 25, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    target = rng.normal(size=4)
    target /= np.linalg.norm(target)
    # a target per quaternion goes through quat_multiply; one target through the gathered products
    np.testing.assert_array_equal(quat_difference(q, target), quat_difference(q, np.broadcast_to(target, q.shape)))


# ---------------------------------------------------------------- weights validation


@pytest.mark.parametrize(
    "data",
    [
        {"in_hand": [float("nan"), 0.0, 0.0]},
        {"orientation": float("inf")},
        {"linear_velocity": [0.0, 0.0, float("-inf")]},
        {"linear_velocity": [0.0, float("nan"), 0.0]},
        {"orientation": -1.0},
        {"hold_ball": -0.1},
        {"in_hand": [1.0, -1.0, 1.0]},
        {"weights": {"bogus": 1.0}},
        {"weights": {}, "extra_table": {}},
        {"norms": {"in_hand": {"name": "cubic"}}},
        {"norms": {"bogus_term": {"name": "abs"}}},
        {"norms": {"in_hand": {"name": "l2", "param": -0.1}}},
        {"norms": {"in_hand": {"name": "l2", "param": float("nan")}}},
        {"in_hand": [1.0, 2.0]},
    ],
)
def test_invalid_weights_raise_config_error(data):
    with pytest.raises(ConfigError):
        cost_config_from_dict(data)


def test_unknown_key_is_named_in_the_message():
    with pytest.raises(ConfigError, match="bogus"):
        cost_config_from_dict({"weights": {"bogus": 1.0}})
    with pytest.raises(ConfigError, match="cubic"):
        cost_config_from_dict({"norms": {"in_hand": {"name": "cubic"}}})


def test_negative_linear_velocity_weight_is_allowed():
    cfg = cost_config_from_dict({"linear_velocity": [0.0, 0.0, -120.0]})
    assert cfg.weights.linear_velocity == (0.0, 0.0, -120.0)


def test_toml_weights_merge_over_defaults(tmp_path):
    path = tmp_path / "weights.toml"
    path.write_text(
        "[weights]\n"
        "orientation = 5.0\n"
        "linear_velocity = [0.0, 0.0, -120.0]\n"
        "\n"
        "[norms.in_hand]\n"
        'name = "l2"\n'
        "param = 0.05\n"
    )
    base = RollingTask.default_cost
    cfg = load_cost_config(path, base)
    assert cfg.weights.orientation == 5.0
    assert cfg.weights.linear_velocity == (0.0, 0.0, -120.0)
    # untouched keys keep the task defaults
    assert cfg.weights.in_hand == base.weights.in_hand
    assert cfg.weights.hold_ball == 10.0
    assert cfg.weights.faive_actuator == 0.1
    assert cfg.norms["in_hand"] == NormChoice(name="l2", param=0.05)
    # the base is not modified
    assert base.weights.orientation == 20.0


def test_toml_weights_at_top_level(tmp_path):
    path = tmp_path / "weights.toml"
    path.write_text("hold_ball = 3.5\n")
    cfg = load_cost_config(path, RollingTask.default_cost)
    assert cfg.weights.hold_ball == 3.5
    assert cfg.weights.orientation == 20.0


@pytest.mark.parametrize("text", ["orientation = nan\n", "orientation = inf\n", "height = -2.0\n", "nope = 1.0\n"])
def test_invalid_toml_values_raise_with_the_path(tmp_path, text):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"bad\.toml"):
        load_cost_config(path)


def test_missing_or_malformed_toml_raises(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_cost_config(tmp_path / "absent.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("orientation = = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_cost_config(broken)


def test_a_weights_file_that_is_not_text_is_a_config_error(tmp_path):
    path = tmp_path / "weights.toml"
    path.write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(ConfigError, match="is not text"):
        load_cost_config(path, RollingTask.default_cost)


EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "weights"


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.toml")), ids=lambda p: p.stem)
def test_example_weight_files_set_every_term_they_name(path):
    """Each example is the paper's full set for its task, so it overrides every default it names."""
    from dexmpc.tasks.registry import get_task_class

    task = get_task_class(path.stem.removesuffix("_paper"))
    cost = load_cost_config(path, task.default_cost)
    named = tomllib.loads(path.read_text())
    for term, value in named.items():
        got = getattr(cost.weights, term)
        np.testing.assert_allclose(np.atleast_1d(got), np.atleast_1d(value), err_msg=f"{path.name}: {term}")


TWIN_ORIENTATION = {"+x": 35.0, "-x": 35.0, "-y": 50.0, "+y": 30.0, "+z": 38.0}  # the examples' Orientation weights


@pytest.mark.parametrize(
    "axis, name", [("+x", "mppi"), ("-x", "mppi"), ("-y", "mppi"), ("+y", "mppi"), ("+z", "ps")]
)
def test_the_twin_rolling_examples_plan_with_their_planner_and_orientation_weight(scene, axis, name):
    from dexmpc.runtime.episode import file_planner
    from dexmpc.tasks.rolling import RollingTask

    path = EXAMPLES.parent / "twin" / f"rolling_{axis}.toml"
    cost, planner = RollingTask.defaults_for(axis=axis)
    loaded = (file_planner(path, planner, scene.model).name, load_cost_config(path, cost).weights.orientation)
    assert loaded == (name, TWIN_ORIENTATION[axis])
