"""Our own parametric MJCF of the Faive Hand P0, built from capsules and a box (no meshes).

Each rolling contact joint (finger MCP, PIP, DIP; thumb PIP, DIP) is two coaxial virtual hinges a
small distance apart, held equal by a fixed tendon q_a - q_b in [-0.001, 0.001]; the DIP follows
the PIP through the fixed tendon 0.71 q_PIP - q_DIP. Position actuators command the per-hinge
(half) angle, as on the authors' model.

Collision filtering: hand geoms collide with the ball (and the ball with the floor) but not with
each other. The real hand's links never interpenetrate in the ball tasks, and skipping the
finger-finger pairs keeps rollouts fast.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from dexmpc.models.hand_spec import HandSpec
from dexmpc.models.p0_params import FingerParams, HandParams

# contype/conaffinity bits: hand (1, 0) touches the ball (3, 3); the floor (2, 2) touches the ball.
HAND_CONTACT = 'contype="1" conaffinity="0"'

FLEX_AXIS = "0 -1 0"  # rotating +x toward +z (the palm normal) curls a finger


def _fmt(*values: float) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def _unit(x: float, y: float, z: float) -> tuple[float, float, float]:
    n = math.sqrt(x * x + y * y + z * z)
    return x / n, y / n, z / n


def _rolling_chain(
    prefix: str,
    lengths: tuple[float, float, float],
    masses: tuple[float, float, float],
    radii: tuple[float, float, float],
    direction: tuple[float, float, float],
    axis: str,
    p: HandParams,
    with_mcp: bool,
) -> str:
    """Bodies of a finger from its first rolling joint to the tip, along `direction`.

    Link lengths are joint centre to joint centre (the tip for the distal link). The chain starts at
    the current body's origin, which is the first hinge of the first rolling joint (with_mcp) or
    the PIP's first hinge (thumb: its MCP is a plain hinge, handled by the caller).
    """
    s_mcp, s_pip, s_dip = p.hinge_spacing
    dx, dy, dz = direction
    joints = (("mcp", s_mcp, p.mcp_range), ("pip", s_pip, p.pip_range), ("dip", s_dip, p.dip_range))
    if not with_mcp:
        joints = joints[1:]
    link_names = ("proximal", "middle", "distal")[3 - len(joints) :]
    link_lengths = lengths[3 - len(joints) :]
    link_masses = masses[3 - len(joints) :]
    link_radii = radii[3 - len(joints) :]
    vm = p.virtual_body_mass
    xml = []
    closers = []
    prev_span = 0.0
    for i, ((jname, spacing, jrange), link, length, mass, radius) in enumerate(
        zip(joints, link_names, link_lengths, link_masses, link_radii, strict=True)
    ):
        next_spacing = joints[i + 1][1] if i + 1 < len(joints) else 0.0
        # distance from this link's origin (hinge b) to the next joint's hinge a (or the tip)
        span = length - spacing / 2 - next_spacing / 2
        pos_virt = "0 0 0" if i == 0 else _fmt(dx * prev_span, dy * prev_span, dz * prev_span)
        tip_end = span - radius if i + 1 == len(joints) else span - 0.002
        xml.append(
            f'<body name="{prefix}_{jname}_virt" pos="{pos_virt}">'
            f'<joint name="{prefix}_{jname}_a" axis="{axis}" range="{_fmt(*jrange)}"/>'
            f'<inertial pos="0 0 0" mass="{vm}" diaginertia="4e-10 4e-10 3e-10"/>'
            f'<body name="{prefix}_{link}" pos="{_fmt(dx * spacing, dy * spacing, dz * spacing)}">'
            f'<joint name="{prefix}_{jname}_b" axis="{axis}" range="{_fmt(*jrange)}"/>'
            f'<geom name="{prefix}_{link}" type="capsule" size="{radius:.6g}" mass="{mass:.6g}" '
            f'fromto="{_fmt(dx * 0.002, dy * 0.002, dz * 0.002, dx * tip_end, dy * tip_end, dz * tip_end)}" '
            f"{HAND_CONTACT}/>"
        )
        if i + 1 == len(joints):
            tip = span
            xml.append(f'<site name="{prefix}_tip" pos="{_fmt(dx * tip, dy * tip, dz * tip)}" size="0.003"/>')
        closers.append("</body></body>")
        prev_span = span
    return "".join(xml) + "".join(reversed(closers))


def finger_frame(f: FingerParams) -> np.ndarray:
    """Rotation whose columns are the finger's direction, minus its flexion axis, and their cross."""
    psi, beta = math.radians(f.splay_deg), math.radians(f.convergence_deg)
    direction = np.array([math.cos(psi), math.sin(psi), 0.0])
    axis0 = np.array([math.sin(psi), -math.cos(psi), 0.0])  # flexion axis without convergence
    return _frame(direction, axis0 * math.cos(beta) + np.cross(direction, axis0) * math.sin(beta))


def _finger_xml(f: FingerParams, p: HandParams) -> str:
    s_mcp = p.hinge_spacing[0]
    frame = finger_frame(f)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, frame.flatten())
    # the MCP joint centre sits at (base_x, base_y); its first hinge half a spacing back
    start = np.array([f.base_x, f.base_y, -p.link_radii[0]]) - frame[:, 0] * s_mcp / 2
    knuckle_offset = np.array([p.knuckle_x_offset, p.knuckle_y_offset, p.knuckle_z_offset])
    if knuckle_offset.any():  # the finger bases sit on the knuckle strip
        start = start + knuckle_offset
    chain = _rolling_chain(f.name, f.lengths, f.masses, p.link_radii, (1.0, 0.0, 0.0), FLEX_AXIS, p, True)
    return f'<body name="{f.name}_base" pos="{_fmt(*start)}" quat="{_fmt(*quat)}">{chain}</body>'


def _frame(direction: np.ndarray, flex_axis: np.ndarray) -> np.ndarray:
    """Columns: the link direction, minus the flexion axis (made orthogonal), and their cross."""
    d = direction / np.linalg.norm(direction)
    a = flex_axis - d * (flex_axis @ d)
    a /= np.linalg.norm(a)
    return np.column_stack([d, -a, np.cross(d, -a)])


def _thumb_xml(p: HandParams) -> str:
    t = p.thumb
    # The thumb's local frame: +x along the thumb, (0, -1, 0) its PIP/DIP flexion axis.
    frame = _frame(np.array(t.direction), np.array(t.flex_axis))
    base_pos = np.add(t.base_pos, p.thumb_base_offset) if any(p.thumb_base_offset) else t.base_pos
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, frame.flatten())
    cmc_axis = frame.T @ np.array(_unit(*t.cmc_axis))
    mcp_axis = frame.T @ np.array(_unit(*t.mcp_axis))
    s_pip = p.hinge_spacing[1]
    first = t.lengths[0] - s_pip / 2
    chain = _rolling_chain(
        "thumb",
        t.lengths,
        t.masses[1:],
        (t.radius, t.radius * 0.9, t.radius * 0.85),
        (1.0, 0.0, 0.0),
        FLEX_AXIS,
        p,
        False,
    )
    return (
        f'<body name="thumb_base" pos="{_fmt(*base_pos)}" quat="{_fmt(*quat)}">'
        f'<joint name="thumb_cmc" axis="{_fmt(*cmc_axis)}" range="{_fmt(*t.cmc_range)}"/>'
        f'<geom name="thumb_base" type="capsule" size="{t.radius:.6g}" mass="{t.masses[0]:.6g}" '
        f'fromto="0 0 0 {t.cmc_to_mcp - 0.004:.6g} 0 0" {HAND_CONTACT}/>'
        f'<body name="thumb_proximal" pos="{t.cmc_to_mcp:.6g} 0 0">'
        f'<joint name="thumb_mcp" axis="{_fmt(*mcp_axis)}" range="{_fmt(*t.mcp_range)}"/>'
        f'<geom name="thumb_proximal" type="capsule" size="{t.radius:.6g}" mass="{t.masses[1]:.6g}" '
        f'fromto="0.002 0 0 {first - 0.002:.6g} 0 0" {HAND_CONTACT}/>'
        f'<body name="thumb_chain" pos="{first:.6g} 0 0">{chain}</body>'
        "</body></body>"
    )


def _palm_turn(p: HandParams) -> np.ndarray:
    """The palm's orientation in the hand frame: palm_tilt_deg about y after palm_roll_deg about x."""
    tilt, roll = np.empty(4), np.empty(4)
    mujoco.mju_axisAngle2Quat(tilt, np.array([0.0, 1.0, 0.0]), math.radians(p.palm_tilt_deg))
    mujoco.mju_axisAngle2Quat(roll, np.array([1.0, 0.0, 0.0]), math.radians(p.palm_roll_deg))
    quat = np.empty(4)
    mujoco.mju_mulQuat(quat, tilt, roll)
    return quat


def _palm_pose(p: HandParams) -> str:
    """The palm box's pos (and quat, when turned) attributes: its top surface through
    (palm_center_x, 0, palm_z_offset), turned there by palm_tilt_deg about y and palm_roll_deg about x."""
    palm_cx = p.palm_start_x + p.palm_length / 2
    if not (p.palm_tilt_deg or p.palm_roll_deg or p.palm_z_offset):  # the drawing's flat palm, as it always was
        return f'pos="{_fmt(palm_cx, 0, -p.palm_thickness / 2)}"'
    quat = _palm_turn(p)
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, quat)
    pivot = np.array([p.palm_center_x, 0.0, p.palm_z_offset])
    centre = pivot + rotation.reshape(3, 3) @ np.array([palm_cx - p.palm_center_x, 0.0, -p.palm_thickness / 2])
    return f'pos="{_fmt(*centre)}" quat="{_fmt(*quat)}"'


def hand_xml(p: HandParams | None = None) -> str:
    """The hand as a standalone MJCF document: a root body `hand` in the hand frame."""
    p = p or HandParams()
    knuckle_cx = p.palm_start_x + p.palm_length + p.knuckle_length / 2 + p.knuckle_x_offset
    knuckle_z = -p.palm_thickness / 2 + p.knuckle_z_offset
    base_size = _fmt(p.base_length / 2, p.base_width / 2, (p.base_height + p.base_depth) / 2)
    base_c = (p.palm_start_x - p.base_length / 2, 0.0, (p.base_height - p.base_depth) / 2)
    fingers = "".join(_finger_xml(f, p) for f in p.fingers)
    tendons = []
    actuators = [
        f'<position name="thumb_cmc" joint="thumb_cmc" kp="{p.kp_thumb}" ctrlrange="{_fmt(*p.thumb.cmc_range)}"/>',
        f'<position name="thumb_mcp" joint="thumb_mcp" kp="{p.kp_thumb}" ctrlrange="{_fmt(*p.thumb.mcp_range)}"/>',
        f'<position name="thumb_pip" joint="thumb_pip_b" kp="{p.kp_pip}" ctrlrange="{_fmt(*p.pip_range)}"/>',
    ]
    for name, has_mcp in [("thumb", False)] + [(f.name, True) for f in p.fingers]:
        for j in ("mcp", "pip", "dip") if has_mcp else ("pip", "dip"):
            tendons.append(
                f'<fixed name="{name}_{j}_rolling"><joint joint="{name}_{j}_a" coef="1"/>'
                f'<joint joint="{name}_{j}_b" coef="-1"/></fixed>'
            )
        tendons.append(
            f'<fixed name="{name}_dip_coupling"><joint joint="{name}_pip_b" coef="{p.dip_coupling}"/>'
            f'<joint joint="{name}_dip_a" coef="-1"/></fixed>'
        )
        if has_mcp:
            actuators.append(
                f'<position name="{name}_mcp" joint="{name}_mcp_b" kp="{p.kp_mcp}" ctrlrange="{_fmt(*p.mcp_range)}"/>'
            )
            actuators.append(
                f'<position name="{name}_pip" joint="{name}_pip_b" kp="{p.kp_pip}" ctrlrange="{_fmt(*p.pip_range)}"/>'
            )
    r = p.rolling_tendon_range
    return f"""<mujoco model="dexmpc_p0_hand">
  <compiler angle="radian"/>
  <default>
    <joint type="hinge" limited="true" damping="{p.damping}" armature="{p.armature}"
           frictionloss="{p.frictionloss}"/>
    <geom friction="{_fmt(*p.friction)}" condim="3" rgba="0.85 0.85 0.82 1"/>
    <position ctrllimited="true" forcelimited="true" forcerange="{-p.force_range} {p.force_range}"/>
    <tendon limited="true" range="{-r} {r}"/>
  </default>
  <worldbody>
    <body name="hand">
      <geom name="palm" type="box" size="{_fmt(p.palm_length / 2, p.palm_width / 2, p.palm_thickness / 2)}"
            {_palm_pose(p)} mass="0.14" {HAND_CONTACT} rgba="0.3 0.3 0.32 1"/>
      <geom name="knuckles" type="box" size="{_fmt(p.knuckle_length / 2, p.palm_width / 2, p.palm_thickness / 2)}"
            pos="{_fmt(knuckle_cx, p.knuckle_y_offset, knuckle_z)}" mass="0.01" {HAND_CONTACT} rgba="0.3 0.3 0.32 1"/>
      <geom name="base" type="box" size="{base_size}"
            pos="{_fmt(base_c[0], base_c[1], base_c[2])}" mass="1.0" {HAND_CONTACT} rgba="0.15 0.15 0.17 1"/>
      {_thumb_xml(p)}
      {fingers}
    </body>
  </worldbody>
  <tendon>{"".join(tendons)}</tendon>
  <actuator>{"".join(actuators)}</actuator>
</mujoco>"""


def resting_center(p: HandParams, ball_radius: float) -> np.ndarray:
    """Where a ball of `ball_radius` lowered onto the palm over palm_center_x rests: its centre less
    the radius in z, hand frame. The drawing's flat palm gives (palm_center_x, 0, 0); a turned palm
    surface through (palm_center_x, 0, palm_z_offset) holds the centre r / n_z above it, n_z the z
    of its normal, cos(tilt) cos(roll)."""
    normal_z = math.cos(math.radians(p.palm_tilt_deg)) * math.cos(math.radians(p.palm_roll_deg))
    lift = ball_radius / normal_z - ball_radius
    return np.array([p.palm_center_x, 0.0, p.palm_z_offset + lift])


def hand_spec(p: HandParams | None, ball_radius: float) -> HandSpec:
    """Our P0 hand, ready for the scene builder: the ball rests on its palm as `p` places the palm,
    and is measured from the drawing's palm point wherever that is."""
    p = p or HandParams()
    reference = np.array([p.palm_center_x, 0.0, 0.0])
    spec = mujoco.MjSpec.from_string(hand_xml(p))
    return HandSpec(spec, "hand", np.eye(3), resting_center(p, ball_radius), reference)
