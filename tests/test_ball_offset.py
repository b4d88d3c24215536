"""--ball-offset (issue 17): where the plant's palm holds the ball against the planner's model's,
measured as a lab does (the ball placed on the palm, its markers fitted) and added to every tracked
position in the paper's sensing."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import one_error_line

from dexmpc.cli.main import main
from dexmpc.estimation.offset import measure_ball_offset
from dexmpc.estimation.shadow import ShadowEstimator
from dexmpc.models.p0_params import HandParams
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.plants.sim import SimPlant
from dexmpc.plants.twin import PlantSpec, build_plant
from dexmpc.runtime.episode import run_task
from dexmpc.runtime.spec import RunSpec
from dexmpc.sensing.markers import MarkerCapture, MarkerNoise
from dexmpc.tasks.rolling import RollingTask

EXACT_MARKERS = MarkerNoise(noise_std_m=0.0, occluded_fraction=0.5, dropout_probability=0.0, outlier_fraction=0.0)
RAISED_MM = 6.0  # the planner's palm this much higher than the plant's


@pytest.fixture(scope="module")
def scene():
    return build_scene()


def _gauge(plant_scene, planner_scene) -> SimPlant:
    markers = MarkerCapture(MarkerNoise(), ball_radius=plant_scene.options.ball_radius, seed=3)
    ctrl = RollingTask(plant_scene).initial_ctrl()
    return SimPlant(plant_scene, ctrl, None, planner_model=planner_scene.model, markers=markers)


def test_the_offset_measured_on_the_planners_own_model_is_zero(scene):
    offset = measure_ball_offset(_gauge(scene, scene), scene)
    np.testing.assert_allclose(offset, 0.0, atol=1e-3)


def test_the_offset_measured_under_a_higher_model_resting_point_is_its_height(scene):
    """The planner's model rests the ball RAISED_MM higher on its palm than the plant does."""
    up = scene.hand_to_world @ np.array([0.0, 0.0, RAISED_MM / 1000])
    raised = replace(scene, ball_rest_pos=scene.ball_rest_pos + up)
    offset = measure_ball_offset(_gauge(scene, raised), raised)
    np.testing.assert_allclose(offset, [0.0, 0.0, RAISED_MM / 1000], atol=1e-3)


def test_the_offset_measured_under_a_raised_palm_is_its_height(scene):
    """The planner's palm (HandParams.palm_z_offset) RAISED_MM higher than the plant's."""
    raised = build_scene(SceneOptions(hand_params=HandParams(palm_z_offset=RAISED_MM / 1000)))
    offset = measure_ball_offset(_gauge(scene, raised), raised)
    np.testing.assert_allclose(offset, [0.0, 0.0, RAISED_MM / 1000], atol=1e-3)


def test_the_shadow_adds_the_offset_to_the_tracked_ball(scene):
    task = RollingTask(scene)
    offset = np.array([0.002, -0.003, 0.004])
    plant = build_plant(PlantSpec(markers=EXACT_MARKERS), scene, task.initial_ctrl(), task)
    positions = []
    for ball_offset in (None, offset):
        shadow = ShadowEstimator(scene, task.initial_ctrl(), ball_offset=ball_offset)
        plant.reset(np.random.default_rng(0))
        shadow.reset(plant.time)
        estimate = shadow.estimate(plant.observe())
        positions.append(scene.sensor(estimate.sensordata, "ball_world_pos").copy())
    np.testing.assert_allclose(positions[1] - positions[0], scene.hand_to_world @ offset, atol=1e-9)


def test_a_run_records_the_offset_it_measured():
    spec = RunSpec(
        "rolling", duration=0.1, nthread=1, plant=PlantSpec("perturbed", perturb={"friction": 0.8}),
        feedback="markers", ball_offset="measure",
    )  # fmt: skip
    result, _ = run_task(spec)
    feedback = result["config"]["plant"]["feedback"]
    assert feedback["ball_offset_from"] == "measured" and len(feedback["ball_offset_mm"]) == 3


def test_a_given_offset_reaches_the_runs_record(tmp_path):
    out = tmp_path / "run.json"
    code = main(["run", "rolling", "--duration", "0.1", "--nthread", "1", "--feedback", "markers",
                 "--ball-offset", "1,-2,3", "--json", str(out)])  # fmt: skip
    assert code == 0
    assert json.loads(out.read_text())["config"]["plant"]["feedback"]["ball_offset_mm"] == [1.0, -2.0, 3.0]


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--ball-offset", "1,2,3"], "only used with --feedback markers"),
        (["--feedback", "markers", "--ball-offset", "1,2"], "X,Y,Z"),
        (["--feedback", "markers", "--ball-offset", "1,2,nan"], "finite"),
        (["--feedback", "markers", "--ball-offset", "0,0,80"], "not a hand's"),
    ],
)
def test_bad_ball_offsets_are_one_line_with_exit_2(tmp_path, capsys, flags, message):
    out = tmp_path / "run.json"
    assert main(["run", "rolling", "--duration", "0.1", "--json", str(out), *flags]) == 2
    assert message in one_error_line(capsys.readouterr().err)
    assert not out.exists()


def test_a_hand_run_refuses_to_measure_the_offset(capsys):
    assert main(["hand", "rehearse", "rolling", "--ball-offset", "measure"]) == 2
    assert "give X,Y,Z in mm" in one_error_line(capsys.readouterr().err)
