"""Dimensions of the Faive Hand P0, as parameters of our own primitive-geom model.

Numbers are facts about the real hand (link lengths, widths, hinge spacings, ranges, gains, masses).
All lengths in metres, angles in radians, masses in kilograms.

Hand frame (the task frame, used everywhere in dexmpc): origin at the wrist end of the palm,
+x from the wrist toward the fingertips, +z the palm normal (out of the palm), +y = z cross x,
across the palm (parallel to the finger MCP hinge axes; for this right hand it points from the
thumb side to the pinky side).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class FingerParams:
    """One long finger (index, middle, ring, pinky)."""

    name: str
    base_x: float  # x of the MCP joint centre
    base_y: float  # y of the finger centre line
    lengths: tuple[float, float, float]  # contact-to-contact proximal / middle / distal
    masses: tuple[float, float, float]
    # The fingers fan out (splay: yaw of the finger about the palm normal, + toward +y) and their
    # hinge axes are tilted about the finger (convergence, + turns a flexing tip toward -y), so a
    # curling hand closes in on the palm centre like the real one.
    splay_deg: float = 0.0
    convergence_deg: float = 0.0


@dataclass(frozen=True)
class ThumbParams:
    """The thumb at rest lies beside the palm pointing out (-y). Directions are in the hand frame
    at zero joint angles, rounded from the real hand's kinematics."""

    base_pos: tuple[float, float, float] = (0.062, -0.030, -0.002)  # CMC joint
    direction: tuple[float, float, float] = (-0.21, -0.95, 0.25)  # CMC toward the tip
    cmc_axis: tuple[float, float, float] = (-0.70, 0.30, 0.65)  # swings the thumb over the palm
    mcp_axis: tuple[float, float, float] = (-0.70, -0.09, -0.71)
    flex_axis: tuple[float, float, float] = (-0.09, 0.28, 0.955)  # PIP and DIP curl the tip
    cmc_to_mcp: float = 0.015  # the CMC is two plain hinges this far apart
    lengths: tuple[float, float, float] = (0.038, 0.0265, 0.029)
    masses: tuple[float, float, float, float] = (0.0026, 0.0084, 0.0056, 0.0040)
    cmc_range: tuple[float, float] = (0.0, 2.27)
    mcp_range: tuple[float, float] = (-1.66, 1.05)
    radius: float = 0.0080


@dataclass(frozen=True)
class HandParams:
    palm_length: float = 0.086  # along x
    palm_width: float = 0.077  # along y
    palm_thickness: float = 0.020
    palm_start_x: float = 0.005  # x of the palm's wrist edge
    palm_center_x: float = 0.070  # the ball's optimal point (3.5 cm clear of the wrist base)
    knuckle_length: float = 0.014  # strip between the palm and the MCP joints
    # Offsets a calibration may fit (docs/calibration.md); zero is the real hand's drawing. The palm
    # surface turns about the hand's y axis through its point under the ball target (palm_center_x),
    # + sloping down toward the fingers; it and the knuckle strip move by their offsets, the finger
    # bases with the knuckles and the thumb base by its own. The ball's target moves onto the palm
    # (p0_hand.resting_center); the hand frame, and the point logs measure the ball from, stay.
    # palm_roll_deg turns it about its own x axis (the hand's, tilted with the palm) through the
    # same point, + raising its pinky side (+y).
    palm_tilt_deg: float = 0.0
    palm_roll_deg: float = 0.0
    palm_z_offset: float = 0.0
    knuckle_x_offset: float = 0.0
    knuckle_y_offset: float = 0.0  # across the palm (+ toward the pinky): where the fingers push
    knuckle_z_offset: float = 0.0
    thumb_base_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # the wrist base (motor housing) behind the palm stands this high above the palm surface
    base_length: float = 0.10
    base_width: float = 0.090
    base_height: float = 0.060
    base_depth: float = 0.070
    link_radii: tuple[float, float, float] = (0.0085, 0.0070, 0.0065)  # ~17/14/13 mm thick
    link_width: float = 0.017
    # spacing of the two virtual hinges of each rolling contact joint (MCP, PIP, DIP)
    hinge_spacing: tuple[float, float, float] = (0.018, 0.012, 0.009)
    mcp_range: tuple[float, float] = (0.0, 0.83)
    pip_range: tuple[float, float] = (0.0, 0.96)
    dip_range: tuple[float, float] = (0.0, 0.68)
    dip_coupling: float = 0.71  # q_DIP = 0.71 q_PIP
    rolling_tendon_range: float = 0.001
    virtual_body_mass: float = 0.001
    kp_thumb: float = 1.0  # thumb CMC and MCP
    kp_mcp: float = 2.0
    kp_pip: float = 4.0  # PIP drives the coupled DIP too
    force_range: float = 1.0
    damping: float = 0.05
    armature: float = 0.001
    frictionloss: float = 0.001
    friction: tuple[float, float, float] = (1.0, 0.005, 0.001)
    fingers: tuple[FingerParams, ...] = field(
        default_factory=lambda: (
            FingerParams("index", 0.1140, -0.0353, (0.046, 0.034, 0.027), (0.0091, 0.0048, 0.0039), -6.6, -5.2),
            FingerParams("middle", 0.1160, -0.0118, (0.050, 0.036, 0.027), (0.0104, 0.0054, 0.0039)),
            FingerParams("ring", 0.1110, 0.0117, (0.046, 0.034, 0.027), (0.0091, 0.0048, 0.0039), 6.6, 5.2),
            FingerParams("pinky", 0.1000, 0.0352, (0.042, 0.030, 0.027), (0.0084, 0.0045, 0.0039), 14.5, 12.4),
        )
    )
    thumb: ThumbParams = field(default_factory=ThumbParams)


# Canonical actuator names, in actuator order; both hand models expose exactly these.
ACTUATOR_NAMES: tuple[str, ...] = (
    "thumb_cmc",
    "thumb_mcp",
    "thumb_pip",
    "index_mcp",
    "index_pip",
    "middle_mcp",
    "middle_pip",
    "ring_mcp",
    "ring_pip",
    "pinky_mcp",
    "pinky_pip",
)
