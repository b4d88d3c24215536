"""``--feedback markers``: the paper's state injection ("the simulation runs alongside").

The planner's own MjData, the shadow, is stepped with the commands the plant gets. At every control
step the ball's position is set from the motion-capture tracker and its velocity from the tracker's
filter; its orientation is held fixed (the markers do not give it, and the rolling target is then
always the same lead ahead of it, the paper's rule) and its angular velocity zeroed. The hand's
joints come from the shadow alone, as on the paper's hand, which measures none; ``joint_feedback``
True copies the plant's joint angles in instead, for diagnosis, and "ekf" writes in the joint angles
and velocities a JointEKF (dexmpc/hardware/ekf.py) estimates from the plant's tendon lengths, as a
tendon-driven hand's motor encoders would give them.
"""

from __future__ import annotations

import math
from typing import Literal

import mujoco
import numpy as np

from dexmpc.estimation.base import Estimate, Estimator
from dexmpc.estimation.injection import write_ball, write_joint_values, write_joints
from dexmpc.estimation.offset import offset_mm
from dexmpc.hardware.ekf import JointEKF, JointEKFConfig
from dexmpc.models.scene import Scene
from dexmpc.planners.rollout_backend import get_state
from dexmpc.plants.base import Observation
from dexmpc.sensing.markers import MARKER_RADIUS
from dexmpc.sensing.tracker import BallTracker, TrackerConfig


class ShadowEstimator(Estimator):
    name = "markers"

    def __init__(
        self,
        scene: Scene,
        initial_ctrl: np.ndarray,
        tracker: TrackerConfig | None = None,
        *,
        joint_feedback: bool | Literal["ekf"] = False,
        seed: int = 0,
        ekf: JointEKFConfig | None = None,
        ball_offset: np.ndarray | None = None,
    ) -> None:
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        self.initial_ctrl = np.asarray(initial_ctrl, dtype=float)
        self.tracker_config = tracker or TrackerConfig()
        if joint_feedback not in (False, True, "ekf"):
            raise ValueError(f"joint feedback must be False, True or 'ekf' (got {joint_feedback!r})")
        self.joint_feedback = joint_feedback
        self.ekf = JointEKF(config=ekf) if joint_feedback == "ekf" else None
        self._ekf_time = math.nan
        self.seed = seed
        self.resets = 0
        self.tracker = self._new_tracker()
        self._fixed_quat = np.array([1.0, 0.0, 0.0, 0.0])
        # palm frame, m: added to every tracked position (dexmpc/estimation/offset.py); None: none
        self.ball_offset = None if ball_offset is None else np.asarray(ball_offset, dtype=float).copy()
        self._palm_site = self.model.site("ball_target").id

    def _new_tracker(self) -> BallTracker:
        radius = self.scene.options.ball_radius + MARKER_RADIUS
        return BallTracker(radius, self.tracker_config, seed=self.seed + self.resets)

    def describe(self) -> dict:
        return {
            "name": self.name,
            "joint_feedback": self.joint_feedback,
            "tracker": self.tracker_config.model_dump(),
            **({"ekf": self.ekf.config.model_dump()} if self.ekf is not None else {}),
            **({"ball_offset_mm": offset_mm(self.ball_offset)} if self.ball_offset is not None else {}),
        }

    def reset(self, time: float) -> None:
        """The shadow at rest in the hand's initial pose, the ball on its resting point; a new track."""
        self.scene.reset(self.data)
        self.scene.set_hand_pose(self.data, self.initial_ctrl)
        self.data.time = time
        self._new_track()
        if self.ekf is not None:
            self.ekf.reset(self.initial_ctrl[: len(self.ekf.angles)])
            self._ekf_time = time

    def restart_ball(self, time: float) -> None:
        """A dropped ball put back on the palm: a new track and the shadow's ball at rest on its
        resting point, the shadow's hand where its commands have taken it. A drop moves only the
        ball; re-posing the shadow's hand at rest would leave it apart from the plant's fingers for
        as long as they take to reach their command again, just when the ball is put back."""
        self._step_to(time)
        self.scene.place_ball(self.data)
        self._new_track()

    def _new_track(self) -> None:
        """A new track for the ball just placed in the shadow, its orientation the one held fixed."""
        self.resets += 1
        self.tracker = self._new_tracker()
        mujoco.mj_forward(self.model, self.data)
        self._fixed_quat = self.data.qpos[self.scene.ball_qpos][3:].copy()

    def apply(self, ctrl: np.ndarray) -> None:
        self.data.ctrl[:] = ctrl

    def _step_to(self, t: float) -> None:
        while self.data.time < t - 1e-9:
            mujoco.mj_step(self.model, self.data)
            if not (np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all()):
                ctrl = self.data.ctrl.copy()  # the shadow blew up: re-pose it, keep the command
                self.reset(t)
                self.data.ctrl[:] = ctrl
                return
        self.data.time = max(self.data.time, t)

    def estimate(self, obs: Observation) -> Estimate:
        self._step_to(obs.time)
        for frame in obs.markers:
            self.tracker.update(frame)
        measured_at = math.nan  # no fit yet: the shadow's ball runs on its own
        track = self.tracker.estimate_at(obs.time)  # frames arrive after capture: never before the filter
        if track.position is not None:
            position = track.position
            if self.ball_offset is not None:  # the palm's frame now (it moves on an arm)
                position = position + self.data.site_xmat[self._palm_site].reshape(3, 3) @ self.ball_offset
            write_ball(self.scene, self.data, position, self._fixed_quat, track.velocity, np.zeros(3))
            measured_at = track.time - track.age_s
        if self.ekf is not None:
            if obs.tendon_lengths is not None:
                self._filter_joints(obs.time, obs.tendon_lengths)
        elif self.joint_feedback and obs.sensordata is not None:
            write_joints(self.scene, self.data, obs.sensordata)
        mujoco.mj_forward(self.model, self.data)
        return Estimate(obs.time, get_state(self.model, self.data), self.data.sensordata.copy(), measured_at)

    def _filter_joints(self, time: float, lengths: np.ndarray) -> None:
        """The EKF advanced to `time` (constant velocity) and corrected with the tendon lengths; its
        angles and velocities written into the shadow's hand."""
        assert self.ekf is not None
        if time > self._ekf_time:
            self.ekf.predict(time - self._ekf_time)
            self._ekf_time = time
        self.ekf.update(lengths)
        write_joint_values(self.scene, self.data, self.ekf.angles, self.ekf.velocities)
