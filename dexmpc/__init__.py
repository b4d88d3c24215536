"""dexmpc: sampling-based MPC for dexterous in-hand manipulation on the Faive Hand P0."""

import os

# Offscreen rendering needs its OpenGL backend chosen before mujoco is first imported; with no
# display, EGL is the one that works headless.
if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
