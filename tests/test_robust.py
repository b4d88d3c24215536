"""Randomized rollouts: model variations by name, the variants a planner rolls out on, risk measures
that make one cost of a candidate's costs on the variants, and their bad input."""

from __future__ import annotations

import copy
import json
import math

import mujoco
import numpy as np
import pytest
from conftest import ball_in_motion, one_error_line

from dexmpc.cli.main import main
from dexmpc.cost.weights import ConfigError
from dexmpc.models.variations import ModelVariants, check_ranges, parse_ranges, vary_model
from dexmpc.planners.registry import build_planner, planner_config
from dexmpc.planners.risk import aggregate
from dexmpc.planners.rollout_backend import get_state
from dexmpc.tasks.base import HOLD_POSE

TINY = dict(num_samples=4, num_knots=3, horizon=6, sigma=0.3)
FINGERS = ("index", "middle", "ring", "pinky")


@pytest.fixture(scope="module")
def start_state(scene):
    return get_state(scene.model, ball_in_motion(scene))


def _controls(scene, k=3, t=6, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(scene.ctrl_low, scene.ctrl_high, size=(k, t, scene.nu))


def _palm_surface_point(model, x_side: float, y_side: float):
    """World-free: a point of the palm box's top face (x_side, y_side: -1..1 of its half sizes), in
    the hand body's frame."""
    palm = model.geom("palm").id
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, model.geom_quat[palm])
    half = model.geom_size[palm]
    return model.geom_pos[palm] + rotation.reshape(3, 3) @ np.array([x_side * half[0], y_side * half[1], half[2]])


# --- variations -----------------------------------------------------------------------------------


def test_a_friction_factor_scales_every_geoms_sliding_friction(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"friction": 0.5})
    np.testing.assert_allclose(model.geom_friction[:, 0], 0.5 * scene.model.geom_friction[:, 0])


def test_a_variant_applied_from_its_base_does_not_compound(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"kp": 2.0}, scene.model)
    vary_model(model, {"kp": 3.0}, scene.model)
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], 3.0 * scene.model.actuator_gainprm[:, 0])


def test_a_ball_radius_factor_scales_the_balls_collision_size(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"ball_radius": 1.1})
    ball = model.geom("ball").id
    assert (model.geom_size[ball, 0], model.geom_rbound[ball]) == pytest.approx(
        (1.1 * scene.model.geom_size[ball, 0], 1.1 * scene.model.geom_rbound[ball])
    )


def test_a_positive_palm_tilt_lowers_the_palms_finger_end(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"palm_tilt_deg": 20.0})
    before, after = _palm_surface_point(scene.model, 1.0, 0.0), _palm_surface_point(model, 1.0, 0.0)
    assert after[2] < before[2] - 0.005


def test_a_positive_palm_roll_raises_the_palms_pinky_side(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"palm_roll_deg": 5.0})
    before, after = _palm_surface_point(scene.model, 0.0, 1.0), _palm_surface_point(model, 0.0, 1.0)
    assert after[2] > before[2] + 0.002  # the +y (pinky) edge, 38 mm out: sin(5 deg) x 38 mm = 3.3 mm


def test_a_palm_tilt_keeps_the_surface_point_under_the_balls_target(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"palm_tilt_deg": 25.0})
    palm = model.geom("palm").id
    target = scene.model.site("ball_target").pos
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, model.geom_quat[palm])
    local = rotation.reshape(3, 3).T @ (np.array([target[0], target[1], 0.0]) - model.geom_pos[palm])
    assert local[2] == pytest.approx(model.geom_size[palm, 2], abs=1e-9)  # still on the top face


def test_a_palm_height_offset_moves_the_palm_along_its_normal(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"palm_height_mm": 4.0})
    palm = model.geom("palm").id
    assert model.geom_pos[palm, 2] - scene.model.geom_pos[palm, 2] == pytest.approx(0.004)


def test_a_knuckle_height_offset_moves_the_four_finger_bases_with_the_strip(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"knuckle_height_mm": -10.0})
    moved = [model.body(f"{f}_base").pos[2] - scene.model.body(f"{f}_base").pos[2] for f in FINGERS]
    moved.append(model.geom("knuckles").pos[2] - scene.model.geom("knuckles").pos[2])
    np.testing.assert_allclose(moved, -0.010)


def test_a_lateral_knuckle_offset_moves_the_four_finger_bases_with_the_strip_toward_the_pinky(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"knuckle_lateral_mm": 6.0})
    moved = [model.body(f"{f}_base").pos[1] - scene.model.body(f"{f}_base").pos[1] for f in FINGERS]
    moved.append(model.geom("knuckles").pos[1] - scene.model.geom("knuckles").pos[1])
    np.testing.assert_allclose(moved, 0.006)


def test_a_knuckle_offset_leaves_the_thumb_in_place(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"knuckle_offset_mm": 8.0})
    np.testing.assert_array_equal(model.body("thumb_base").pos, scene.model.body("thumb_base").pos)


def test_a_thumb_height_offset_moves_the_thumbs_base(scene):
    model = copy.copy(scene.model)
    vary_model(model, {"thumb_height_mm": 8.0})
    assert model.body("thumb_base").pos[2] - scene.model.body("thumb_base").pos[2] == pytest.approx(0.008)


def test_geometric_variations_match_our_models_own_parameters(scene):
    """Varying the compiled model gives the same hand as building it with the HandParams calibration
    fits (the ball's target aside: a variant keeps the planner's, a calibrated model moves it)."""
    from dataclasses import replace

    from dexmpc.models.p0_params import HandParams
    from dexmpc.models.scene import SceneOptions, build_scene

    model = copy.copy(scene.model)
    vary_model(model, {"palm_height_mm": 2.0, "palm_tilt_deg": 20.0, "knuckle_height_mm": -10.0,
                       "knuckle_offset_mm": 5.0, "thumb_height_mm": 3.0})
    params = replace(HandParams(), palm_tilt_deg=20.0, palm_z_offset=0.002, knuckle_z_offset=-0.010,
                     knuckle_x_offset=0.005, thumb_base_offset=(0.0, 0.0, 0.003))
    built = build_scene(SceneOptions(hand_params=params)).model
    np.testing.assert_allclose(model.geom_pos, built.geom_pos, atol=1e-6)  # the XML writes 6 digits
    np.testing.assert_allclose(model.geom_quat, built.geom_quat, atol=1e-6)
    hand = [b for b in range(model.nbody) if b != model.body("ball").id]  # a variant keeps the ball's target
    np.testing.assert_allclose(model.body_pos[hand], built.body_pos[hand], atol=1e-6)


def test_ranges_parse_from_text():
    assert parse_ranges("friction=0.6:1.4, delay_steps=0:2,kp=0.9") == {
        "friction": (0.6, 1.4),
        "delay_steps": (0.0, 2.0),
        "kp": (0.9, 0.9),
    }


@pytest.mark.parametrize(
    ("ranges", "words"),
    [
        ({"fric": (1, 2)}, "unknown parameter 'fric'"),
        ({"friction": (1.4, 0.6)}, "is inverted"),
        ({"friction": (0.0, 1.0)}, "must be from 0.1 to 10"),
        ({"friction": (math.nan, 1.0)}, "not a finite number"),
        ({"delay_steps": (0, 1.5)}, "whole number of steps"),
        ({"friction": 1.2}, "needs a range [low, high]"),
    ],
)
def test_bad_ranges_are_refused_in_one_line(ranges, words):
    with pytest.raises(ConfigError, match=None) as err:
        check_ranges(ranges)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_palm_variations_need_our_palm_box():
    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body name='ball'><freejoint/><geom size='0.03'/></body></worldbody></mujoco>"
    )
    with pytest.raises(ConfigError, match="palm variations need our hand model"):
        ModelVariants(model, {"palm_tilt_deg": (0.0, 10.0)}, 2)


def test_variant_zero_is_the_nominal_model(scene):
    variants = ModelVariants(scene.model, {"friction": (0.5, 0.6)}, 3, seed=4)
    np.testing.assert_array_equal(variants.models[0].geom_friction, scene.model.geom_friction)


def test_the_other_variants_are_drawn_within_their_ranges(scene):
    variants = ModelVariants(scene.model, {"friction": (0.5, 0.6), "delay_steps": (1, 2)}, 6, seed=4)
    drawn = [v["friction"] for v in variants.values[1:]]
    assert all(0.5 <= f <= 0.6 for f in drawn) and set(variants.delays[1:]) <= {1, 2}


def test_variants_are_the_same_for_the_same_seed(scene):
    a = ModelVariants(scene.model, {"kp": (0.5, 2.0)}, 4, seed=9)
    b = ModelVariants(scene.model, {"kp": (0.5, 2.0)}, 4, seed=9)
    assert a.values == b.values


# --- risk -----------------------------------------------------------------------------------------

COSTS = np.array([[1.0, 2.0, 3.0, 10.0], [4.0, 4.0, 4.0, 4.0]])


@pytest.mark.parametrize(
    ("measure", "expected"),
    [("mean", [4.0, 4.0]), ("worst", [10.0, 4.0]), ("cvar", [6.5, 4.0])],
)
def test_risk_measures_of_known_costs(measure, expected):
    np.testing.assert_allclose(aggregate(COSTS, measure, alpha=0.5), expected)


def test_the_exponential_measure_ranks_as_mujoco_mpcs_transform():
    rng = np.random.default_rng(0)
    costs = rng.uniform(0.0, 3.0, size=(20, 5))
    kappa = 0.7
    mjpc = np.mean((np.exp(kappa * costs) - 1.0) / kappa, axis=1)
    np.testing.assert_array_equal(np.argsort(aggregate(costs, "exponential", risk_aversion=kappa)), np.argsort(mjpc))


def test_the_exponential_measure_does_not_overflow_on_large_costs():
    out = aggregate(np.array([[1e6, 1e6 + 1.0]]), "exponential", risk_aversion=1.0)
    assert np.isfinite(out[0]) and 1e6 < out[0] < 1e6 + 1.0


def test_a_candidate_that_diverges_on_one_variant_is_out():
    costs = np.array([[1.0, np.inf], [5.0, 6.0]])
    assert aggregate(costs, "mean")[0] == np.inf


def test_a_variant_where_every_candidate_diverged_is_left_out():
    costs = np.array([[1.0, np.inf], [5.0, np.inf]])
    np.testing.assert_array_equal(aggregate(costs, "mean"), [1.0, 5.0])


# --- rollouts on variants -------------------------------------------------------------------------


def test_rollouts_on_unvaried_copies_match_the_models_own(scene, backend, start_state):
    controls = _controls(scene)
    states, sensors = backend.run(start_state, controls)
    states, sensors = states.copy(), sensors.copy()
    models = [copy.copy(scene.model) for _ in range(2)]
    _, v_sensors = backend.run_variants(start_state, controls, models, np.zeros(2, dtype=int))
    np.testing.assert_array_equal(v_sensors[:, 1], sensors)


def test_a_delayed_variant_applies_the_controls_late(scene, backend, start_state):
    controls = _controls(scene)
    delayed = np.concatenate([np.repeat(controls[:1, :1], 2, axis=1).repeat(3, axis=0), controls[:, :-2]], axis=1)
    _, sensors = backend.run(start_state, delayed)
    sensors = sensors.copy()
    _, v_sensors = backend.run_variants(start_state, controls, [scene.model], np.array([2]))
    np.testing.assert_array_equal(v_sensors[:, 0], sensors)


def test_a_varied_model_changes_the_rollout(scene, backend, start_state):
    slippery = copy.copy(scene.model)
    vary_model(slippery, {"friction": 0.2})
    _, v_sensors = backend.run_variants(start_state, _controls(scene), [scene.model, slippery], np.zeros(2, int))
    assert not np.allclose(v_sensors[:, 0], v_sensors[:, 1])


def test_a_planners_cost_is_the_risk_measure_of_its_costs_on_the_variants(scene, backend, start_state):
    settings = dict(TINY, variants=3, vary={"friction": (0.3, 1.5)}, risk="worst")
    planner = build_planner(planner_config(settings), backend, scene.ctrl_low, scene.ctrl_high, seed=1)
    planner.reset(HOLD_POSE, 0.0)
    seen = []

    def cost(sensordata):
        seen.append(sensordata.shape)
        return sensordata[:, :, 0].sum(axis=1)  # any per-rollout number

    result = planner.iterate(start_state, 0.0, cost)
    assert seen == [(4 * 3, 6, scene.model.nsensordata)] and result.costs.shape == (4,)


@pytest.mark.parametrize(
    ("settings", "words"),
    [
        ({"variants": 0, "vary": {"friction": (0.5, 1.0)}}, "variants"),
        ({"vary": {"friction": (0.5, 1.0)}}, "vary needs variants > 1"),
        ({"variants": 3}, "needs ranges to draw them from"),
        ({"risk": "median"}, "risk"),
    ],
)
def test_bad_robust_settings_are_refused(settings, words):
    with pytest.raises(ValueError, match=words):
        planner_config(settings)


@pytest.mark.parametrize(
    ("flags", "words"),
    [
        (["--variants", "0"], "--variants: must be between 1 and 64"),
        (["--variants", "2", "--vary", "friction=1.4:0.6"], "is inverted"),
        (["--variants", "2", "--vary", "friction"], "is not NAME=LOW:HIGH"),
    ],
)
def test_bad_robust_flags_exit_2_with_one_line(flags, words, capsys):
    code = main(["run", "rolling", "--duration", "0.1", *flags])
    err = one_error_line(capsys.readouterr().err)
    assert code == 2 and words in err


def test_a_weights_files_variations_reach_the_run_json(tmp_path):
    weights, out = tmp_path / "w.toml", tmp_path / "out.json"
    weights.write_text('[planner]\nvariants = 2\nrisk = "cvar"\nvary = { palm_tilt_deg = [0, 20] }\n')
    argv = ["run", "rolling", "--duration", "0.1", "--weights", str(weights), "--risk-alpha", "0.5", "--json", str(out)]
    assert main(argv) == 0
    planner = json.loads(out.read_text())["config"]["planner"]
    assert (planner["variants"], planner["risk"], planner["risk_alpha"], planner["vary"]) == (
        2, "cvar", 0.5, {"palm_tilt_deg": [0.0, 20.0]}
    )


def test_bench_planner_times_k_times_r_rollouts():
    from dexmpc.runtime.bench import PlannerBench

    bench = PlannerBench(horizon=4, nthread=1, warmup_s=0.0, robust={"variants": 3, "vary": {"kp": (0.8, 1.2)}})
    try:
        assert bench.measure(2, iterations=1).iterations == 1 and bench.base_config.variants == 3
    finally:
        bench.close()


def test_the_shipped_example_of_variations_is_a_valid_planner_table(repo_root, scene):
    from dexmpc.runtime.episode import file_planner
    from dexmpc.tasks.rolling import RollingTask

    path = repo_root / "examples" / "robust" / "twin_geometry.toml"
    config = file_planner(path, RollingTask.planner_defaults, scene.model)
    assert config.variants == 4 and "knuckle_height_mm" in config.vary
