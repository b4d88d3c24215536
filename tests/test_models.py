"""Our parametric P0 hand, and the authors' official MJCF where ../shared provides it."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from dexmpc.models.official import ModelLoadError
from dexmpc.models.p0_params import ACTUATOR_NAMES, HandParams
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.tasks.base import HOLD_POSE
from dexmpc.tasks.rolling import RollingTask

FINGERS = ("index", "middle", "ring", "pinky")

# ctrl ranges of the real hand (rad), in actuator order
CTRL_RANGES = [
    (0.0, 2.27),  # thumb_cmc
    (-1.66, 1.05),  # thumb_mcp
    (0.0, 0.96),  # thumb_pip
    *[(0.0, 0.83), (0.0, 0.96)] * 4,  # finger mcp, pip
]
# kp: thumb cmc/mcp 1, every PIP (thumb too) 4, finger MCP 2
KP = [1.0, 1.0, 4.0, 2.0, 4.0, 2.0, 4.0, 2.0, 4.0, 2.0, 4.0]

# our joints of each rolling joint, and the official model's
OURS_HINGES = {j: (f"{{f}}_{j}_a", f"{{f}}_{j}_b") for j in ("mcp", "pip", "dip")}
OFFICIAL_HINGES = {
    "mcp": ("root2{f}_pp_virt", "root2{f}_pp"),
    "pip": ("{f}_pp2mp_virt", "{f}_pp2mp"),
    "dip": ("{f}_mp2dp_virt", "{f}_mp2dp"),
}


@pytest.fixture(scope="module")
def ours():
    return build_scene(SceneOptions())


@pytest.fixture(scope="module")
def official(official_model_path: Path):
    """The official scene; skips (tests/conftest.py) when ../shared does not have the MJCF."""
    return build_scene(SceneOptions(hand="official", model_path=str(official_model_path)))


def _moving_mass(model: mujoco.MjModel) -> float:
    """Mass of the hand's moving bodies: those not welded to the world, the ball excluded."""
    return float(
        sum(
            model.body_mass[i] for i in range(model.nbody) if model.body_weldid[i] != 0 and model.body(i).name != "ball"
        )
    )


def _link_lengths(model: mujoco.MjModel, hinges: dict[str, tuple[str, str]], finger: str) -> tuple[float, float]:
    """(proximal, middle): distances between rolling-joint centres, each the midpoint of its two
    hinge anchors, in the reset pose."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    centre = {}
    for joint, (a, b) in hinges.items():
        ja, jb = model.joint(a.format(f=finger)).id, model.joint(b.format(f=finger)).id
        centre[joint] = 0.5 * (data.xanchor[ja] + data.xanchor[jb])
    return (
        float(np.linalg.norm(centre["pip"] - centre["mcp"])),
        float(np.linalg.norm(centre["dip"] - centre["pip"])),
    )


def _ball_distance_after_hold(scene, seconds: float = 1.0) -> tuple[float, mujoco.MjData]:
    data = mujoco.MjData(scene.model)
    scene.reset(data)
    data.ctrl[:] = HOLD_POSE
    for _ in range(round(seconds / scene.model.opt.timestep)):
        mujoco.mj_step(scene.model, data)
    return float(np.linalg.norm(scene.sensor(data.sensordata, "ball_pos"))), data


# ---------------------------------------------------------------- our hand


def test_actuators_names_gains_limits(ours):
    m = ours.model
    assert [m.actuator(i).name for i in range(m.nu)] == list(ACTUATOR_NAMES)
    assert m.nu == 11
    np.testing.assert_allclose(m.actuator_ctrlrange, CTRL_RANGES)
    assert np.all(m.actuator_ctrllimited == 1)
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], KP)
    np.testing.assert_allclose(m.actuator_biasprm[:, 1], -np.array(KP))  # position servo: -kp q
    assert np.all(m.actuator_forcelimited == 1)
    np.testing.assert_allclose(m.actuator_forcerange, np.tile([-1.0, 1.0], (11, 1)))
    # the actuators drive the second hinge of each rolling joint
    targets = [m.joint(m.actuator_trnid[i, 0]).name for i in range(m.nu)]
    assert targets[:3] == ["thumb_cmc", "thumb_mcp", "thumb_pip_b"]
    assert targets[3:5] == ["index_mcp_b", "index_pip_b"]


def test_rolling_tendons_and_dip_coupling(ours):
    m = ours.model
    names = [m.tendon(i).name for i in range(m.ntendon)]
    rolling = [i for i, n in enumerate(names) if n.endswith("_rolling")]
    coupling = [i for i, n in enumerate(names) if n.endswith("_dip_coupling")]
    assert len(rolling) == 2 + 4 * 3  # thumb pip, dip; three per finger
    assert len(coupling) == 5
    for i in rolling + coupling:
        assert m.tendon_limited[i] == 1
        np.testing.assert_allclose(m.tendon_range[i], [-0.001, 0.001])
    for i in rolling:  # q_a - q_b
        adr = m.tendon_adr[i]
        np.testing.assert_allclose(m.wrap_prm[adr : adr + 2], [1.0, -1.0])
    for i in coupling:  # 0.71 q_pip_b - q_dip_a
        adr = m.tendon_adr[i]
        np.testing.assert_allclose(m.wrap_prm[adr : adr + 2], [0.71, -1.0])
        finger = names[i].removesuffix("_dip_coupling")
        joints = [m.joint(m.wrap_objid[adr + k]).name for k in range(2)]
        assert joints == [f"{finger}_pip_b", f"{finger}_dip_a"]


def test_virtual_bodies_weigh_one_gram(ours):
    m = ours.model
    virt = [i for i in range(m.nbody) if m.body(i).name.endswith("_virt")]
    assert len(virt) == 14  # one per rolling joint
    np.testing.assert_allclose(m.body_mass[virt], 0.001)


def test_moving_mass(ours):
    m = ours.model
    # thumb 2.6 + 8.4 + 5.6 + 4.0 = 20.6 g; index 9.1 + 4.8 + 3.9 = 17.8; middle 10.4 + 5.4 + 3.9 = 19.7;
    # ring 17.8; pinky 8.4 + 4.5 + 3.9 = 16.8 -> 92.7 g of links, + 14 virtual bodies * 1 g = 106.7 g
    by_name = sum(m.body_mass[i] for i in range(m.nbody) if m.body(i).name not in ("world", "hand", "ball", "mount"))
    assert by_name == pytest.approx(0.1067, abs=1e-9)
    assert _moving_mass(m) == pytest.approx(0.1067, abs=1e-9)


def test_link_lengths_are_the_parameters(ours):
    p = HandParams()
    for f in p.fingers:
        proximal, middle = _link_lengths(ours.model, OURS_HINGES, f.name)
        assert proximal == pytest.approx(f.lengths[0], abs=1e-9)
        assert middle == pytest.approx(f.lengths[1], abs=1e-9)


def test_rolling_hinges_stay_together_when_curled(ours):
    m = ours.model
    data = mujoco.MjData(m)
    ours.reset(data)
    # park the ball far from the hand so nothing blocks the fingers
    data.qpos[ours.ball_qpos.start : ours.ball_qpos.start + 3] = [0.6, 0.6, -0.2]
    data.ctrl[:] = 0.6 * ours.ctrl_high  # e.g. finger MCP 0.6 * 0.83 = 0.498, PIP 0.576
    for _ in range(100):
        mujoco.mj_step(m, data)

    def q(name):
        return float(data.qpos[m.jnt_qposadr[m.joint(name).id]])

    for f in ("thumb", *FINGERS):
        joints = ("pip", "dip") if f == "thumb" else ("mcp", "pip", "dip")
        for j in joints:
            assert abs(q(f"{f}_{j}_a") - q(f"{f}_{j}_b")) < 0.002, (f, j)
        assert abs(0.71 * q(f"{f}_pip_b") - q(f"{f}_dip_a")) < 0.002, f
        # actually curled: the PIP is near its command (0.576), the DIP follows at ~0.71 of it
        assert q(f"{f}_pip_b") > 0.45, f
        assert q(f"{f}_dip_b") > 0.3, f
    for f in FINGERS:
        assert q(f"{f}_mcp_b") > 0.35, f


def test_ball_rests_in_the_palm(ours):
    dist, data = _ball_distance_after_hold(ours)
    assert dist < 0.05  # measured 4.1 cm: it settles against the cupped fingers
    assert not RollingTask(ours).is_dropped(data.sensordata)


# ---------------------------------------------------------------- errors


def test_missing_file_raises_with_the_path(tmp_path):
    missing = tmp_path / "no_such_hand.xml"
    with pytest.raises(ModelLoadError) as info:
        build_scene(SceneOptions(hand="official", model_path=str(missing)))
    assert str(missing.resolve()) in str(info.value)


def test_invalid_xml_raises(tmp_path):
    bad = tmp_path / "broken.xml"
    bad.write_text("<mujoco><worldbody><body name='x'></worldbody>")
    with pytest.raises(ModelLoadError, match=r"broken\.xml"):
        build_scene(SceneOptions(hand="official", model_path=str(bad)))


def test_include_cycle_and_missing_include_raise(tmp_path):
    loop = tmp_path / "loop.xml"
    loop.write_text('<mujoco><include file="loop.xml"/></mujoco>')
    with pytest.raises(ModelLoadError, match="include cycle"):
        build_scene(SceneOptions(hand="official", model_path=str(loop)))
    dangling = tmp_path / "dangling.xml"
    dangling.write_text('<mujoco><include file="absent.xml"/></mujoco>')
    with pytest.raises(ModelLoadError, match=r"absent\.xml"):
        build_scene(SceneOptions(hand="official", model_path=str(dangling)))


def test_official_without_path_and_unknown_hand_raise():
    with pytest.raises(ModelLoadError, match="model-path"):
        build_scene(SceneOptions(hand="official"))
    with pytest.raises(ModelLoadError, match="unknown hand model"):
        build_scene(SceneOptions(hand="shadow"))  # type: ignore[arg-type]


# ---------------------------------------------------------------- the official model


def test_official_loads_with_the_same_actuators(official, ours):
    m, o = ours.model, official.model
    assert [o.actuator(i).name for i in range(o.nu)] == list(ACTUATOR_NAMES)
    np.testing.assert_allclose(o.actuator_ctrlrange, m.actuator_ctrlrange)
    np.testing.assert_allclose(o.actuator_ctrlrange, CTRL_RANGES)
    np.testing.assert_allclose(o.actuator_gainprm[:, 0], KP)
    # every sensor the costs read exists on both, with the same width (the official file brings
    # extra joint sensors of its own, so offsets differ: the costs slice by name)
    for name, sl in ours.sensors.items():
        other = official.sensors[name]
        assert other.stop - other.start == sl.stop - sl.start, name


@pytest.mark.parametrize("finger", FINGERS)
def test_official_link_lengths_match_ours(official, ours, finger):
    p_ours, m_ours = _link_lengths(ours.model, OURS_HINGES, finger)
    p_off, m_off = _link_lengths(official.model, OFFICIAL_HINGES, finger)
    assert p_ours == pytest.approx(p_off, rel=0.15)
    assert m_ours == pytest.approx(m_off, rel=0.15)


def test_official_moving_mass_matches_ours(official, ours):
    assert _moving_mass(ours.model) == pytest.approx(_moving_mass(official.model), rel=0.15)


def test_official_ball_rests_in_the_palm(official):
    dist, data = _ball_distance_after_hold(official)
    # measured 5.3 cm after 1 s, still creeping toward the fingertips (5.5 cm at rest after 3 s): it
    # settles where it did before the resting point moved 12.6 mm up onto the palm's hull
    assert dist < 0.06
    assert not RollingTask(official).is_dropped(data.sensordata)
