"""What every hand model hands to the scene builder."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


@dataclass
class HandSpec:
    """An uncompiled hand whose root body hangs off the world.

    `root_to_hand` rotates root-body coordinates into the hand frame (see p0_params); the scene
    turns the root by it and then by the mount tilt. `palm_center` is where the ball rests, in
    hand-frame coordinates: the centre of a ball lowered onto the palm over its optimal point, less
    the ball's radius in z. `reference` is the hand-frame point logs and calibrations measure the
    ball from, the same whatever a calibration made of the palm (None: `palm_center`).
    """

    spec: mujoco.MjSpec
    root: str
    root_to_hand: np.ndarray
    palm_center: np.ndarray
    reference: np.ndarray | None = None

    def add_hand_site(self, name: str, pos_in_hand: np.ndarray, **kwargs: object) -> mujoco.MjsSite:
        """A site on the root body whose frame is the hand frame."""
        to_root = self.root_to_hand.T
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, to_root.flatten())
        return self.spec.body(self.root).add_site(name=name, pos=to_root @ pos_in_hand, quat=quat, **kwargs)
