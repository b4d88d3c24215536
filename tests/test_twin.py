"""Twin plants (issue 17): the perturbed twin, sensor mapping by name, the sim plant unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from dexmpc.cli.main import main
from dexmpc.cost.weights import ConfigError
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.plants.mapping import ModelMismatch, SensorMap
from dexmpc.plants.twin import PlantSpec, build_plant, parse_perturbation, perturb_model
from dexmpc.runtime.episode import run_task
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.rolling import RollingTask
from tests.conftest import one_error_line

GOLDEN = Path(__file__).parent / "data" / "sim_plant_metrics.json"
TINY = {"num_samples": 4, "horizon": 5}


@pytest.fixture(scope="module")
def scene():
    return build_scene()


def test_a_perturbation_string_gives_its_factors():
    assert parse_perturbation("friction=0.7, ball_mass=1.2,kp=0.8") == {"friction": 0.7, "ball_mass": 1.2, "kp": 0.8}


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("mass=2", "unknown perturbation 'mass'"),
        ("friction=0", "from 0.1 to 10"),
        ("friction=nan", "from 0.1 to 10"),
        ("friction=abc", "is not a number"),
        ("friction", "is not NAME=FACTOR"),
        ("kp=1,kp=2", "given twice"),
        ("", "no perturbation given"),
    ],
)
def test_a_bad_perturbation_is_refused_with_its_reason(text, words):
    with pytest.raises(ConfigError, match=words):
        parse_perturbation(text)


def test_perturbing_scales_friction_mass_and_actuator_stiffness(scene):
    twin = build_scene()
    perturb_model(twin, {"friction": 0.5, "ball_mass": 2.0, "kp": 0.8})
    ball = scene.model.body("ball").id
    np.testing.assert_allclose(twin.model.geom_friction[:, 0], 0.5 * scene.model.geom_friction[:, 0])
    assert twin.model.body_mass[ball] == pytest.approx(2.0 * scene.model.body_mass[ball])
    np.testing.assert_allclose(twin.model.actuator_gainprm[:, 0], 0.8 * scene.model.actuator_gainprm[:, 0])
    np.testing.assert_allclose(twin.model.actuator_biasprm[:, 1], 0.8 * scene.model.actuator_biasprm[:, 1])


def test_the_perturbed_twin_does_not_touch_the_planners_model(scene):
    before = scene.model.geom_friction.copy()
    task = RollingTask(scene)
    build_plant(PlantSpec("perturbed", perturb={"friction": 0.5}), scene, task.initial_ctrl(), task)
    np.testing.assert_array_equal(scene.model.geom_friction, before)


def test_a_twin_plant_reports_no_true_state_only_its_sensors(scene):
    task = RollingTask(scene)
    plant = build_plant(PlantSpec("perturbed", perturb={"kp": 0.9}), scene, task.initial_ctrl(), task)
    plant.reset(np.random.default_rng(0))
    obs = plant.observe()
    assert obs.state is None and obs.sensordata.shape == (scene.model.nsensordata,)


def test_sensors_are_matched_by_name_not_by_index(scene):
    spec = mujoco.MjSpec()
    body = spec.worldbody.add_body(name="b")
    body.add_freejoint()
    body.add_geom(size=[0.1, 0, 0])
    s = mujoco.mjtSensor
    for name, kind in (("extra", s.mjSENS_FRAMEQUAT), ("pos", s.mjSENS_FRAMEPOS)):
        spec.add_sensor(name=name, type=kind, objtype=mujoco.mjtObj.mjOBJ_XBODY, objname="b")
    source = spec.compile()
    target_spec = mujoco.MjSpec()
    tb = target_spec.worldbody.add_body(name="b")
    tb.add_freejoint()
    tb.add_geom(size=[0.1, 0, 0])
    target_spec.add_sensor(name="pos", type=s.mjSENS_FRAMEPOS, objtype=mujoco.mjtObj.mjOBJ_XBODY, objname="b")
    target = target_spec.compile()
    mapped = SensorMap(source, target)(np.arange(7.0))  # extra: 0..3, pos: 4..6
    np.testing.assert_array_equal(mapped, [4.0, 5.0, 6.0])


def test_a_plant_model_without_the_planners_sensors_is_refused(scene):
    bare = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
    with pytest.raises(ModelMismatch, match="lacks the sensor"):
        SensorMap(bare, scene.model)


def test_the_official_twin_is_read_in_the_planners_layout(scene, official_model_path):
    task = RollingTask(scene)
    plant = build_plant(PlantSpec("official", model_path=str(official_model_path)), scene, task.initial_ctrl(), task)
    plant.reset(np.random.default_rng(0))
    obs = plant.observe()
    np.testing.assert_array_equal(
        scene.sensor(obs.sensordata, "ball_world_pos"), plant.scene.sensor(plant.data.sensordata, "ball_world_pos")
    )


def test_the_sim_plant_reproduces_the_metrics_before_the_plant_seam(tmp_path, capsys):
    golden = json.loads(GOLDEN.read_text())
    if (mujoco.__version__, np.__version__) != (golden["mujoco"], golden["numpy"]):
        pytest.skip(f"golden metrics were measured on MuJoCo {golden['mujoco']}, numpy {golden['numpy']}")
    for command, metrics in golden["runs"].items():
        out = tmp_path / "run.json"
        assert main(["run", *command.split(), "--seed", "0", "--nthread", "1", "--json", str(out)]) == 0
        assert json.loads(out.read_text())["metrics"] == metrics, command


def test_a_twin_run_records_its_plant_and_the_step_ages():
    spec = RunSpec(
        "rolling", duration=0.2, nthread=1, planner=TINY, plant=PlantSpec("perturbed", perturb={"damping": 2.0})
    )
    result, _ = run_task(spec)
    assert result["config"]["plant"] == {"name": "perturbed", "perturb": {"damping": 2.0}, "feedback": {"name": "full"}}
    assert len(result["steps"]["plan_age_ms"]) == 6 and "plan_age_ms_p99" in result["metrics"]


@pytest.mark.parametrize(
    "flags",
    [
        ["--plant", "official"],
        ["--plant-model-path", "x.xml"],
        ["--plant", "official", "--plant-model-path", "/nonexistent/faive_hand.xml"],
        ["--plant", "perturbed", "--perturb", "gravity=2"],
        ["--plant", "perturbed", "--perturb", "kp=100"],
        ["--perturb", "kp=0.5"],
        ["--joint-feedback", "true"],
        ["--occlusion", "0.2"],
        ["--realtime", "--lockstep"],
    ],
)
def test_bad_plant_flags_fail_before_any_simulation_with_one_line(flags, capsys):
    assert main(["run", "rolling", "--duration", "0.1", *flags]) == 2
    one_error_line(capsys.readouterr().err)


def test_an_unknown_plant_is_a_usage_error(capsys):
    assert main(["run", "rolling", "--plant", "robot"]) == 2
    assert "invalid choice: 'robot'" in one_error_line(capsys.readouterr().err)


def test_eval_refuses_a_twin_model_that_does_not_load(tmp_path, capsys):
    bad = tmp_path / "hand.xml"
    bad.write_text("<mujoco><worldbody/></mujoco>")
    twin = ["--plant", "official", "--plant-model-path", str(bad)]
    assert main(["eval", "--tasks", "rolling", *twin, "--out", str(tmp_path / "e")]) == 2
    assert "not the Faive P0 hand" in one_error_line(capsys.readouterr().err)


def test_eval_refuses_flags_that_do_not_go_together_before_any_episode(tmp_path, capsys):
    """RunSpec's own checks (here: joint feedback without the paper's sensing) stop `eval` with one
    line and exit 2 before its output folder is made, as they stop `run`."""
    out = tmp_path / "e"
    assert main(["eval", "--tasks", "catching", "--throws", "1", "--joint-feedback", "true", "--out", str(out)]) == 2
    assert "joint feedback is only used with --feedback markers" in one_error_line(capsys.readouterr().err)
    assert not out.exists()


def test_the_arm_scene_has_an_official_twin(official_model_path):
    arm = build_scene(SceneOptions(arm=True))
    task = RollingTask(arm)
    plant = build_plant(PlantSpec("official", model_path=str(official_model_path)), arm, task.initial_ctrl(), task)
    assert plant.scene.options.arm and plant.scene.options.hand == "official"
