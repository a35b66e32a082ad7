"""Doggo: the A1 quadruped walked by the trained low-level policy towards a body-frame waypoint (hierarchical).

The task action a in [-1, 1]^2 is a waypoint WAYPOINT_SCALE * a metres away in the body frame at the start of the
task step (paper section V-A: "policies ... give two-dimensional actions to the low-level policy as a goal
position"). The waypoint is fixed in the world for the step; one task step (0.1 s) is 5 low-level control steps
of 0.02 s, each 2 physics steps of 0.01 s. See envs_bullet/doggo/lowlevel.py for the low-level policy.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import pybullet as p

from envs_bullet.doggo.lowlevel import CONTROL_SUBSTEPS, PHYSICS_DT, LowLevel, MLPPolicy
from envs_bullet.doggo.quadruped import Quadruped
from envs_bullet.robots.base import PlanarState, Robot

WAYPOINT_SCALE = 1.0  # m at |a| = 1
CONTROL_STEPS_PER_TASK_STEP = 5


class DoggoRobot(Robot):
    name = "doggo"
    radius = 0.3  # body 0.36 x 0.19 m plus legs: about 0.5 x 0.3 m standing
    physics_dt = PHYSICS_DT
    substeps = CONTROL_SUBSTEPS * CONTROL_STEPS_PER_TASK_STEP  # 10 physics steps = 0.1 s per task step
    accel_range = 20.0
    speed_range = 2.0
    yaw_rate_range = 10.0
    policy_path: ClassVar[str | None] = None  # None: the shipped weights in envs_bullet/assets/

    def __init__(self, client: int) -> None:
        super().__init__(client)
        self.quad = Quadruped(client)
        self.low = LowLevel(self.quad, MLPPolicy.load(self.policy_path))
        self._tick = 0
        self._waypoint = np.zeros(2)
        self._targets = self.quad.stand.copy()
        self._rest_q = self.quad.stand.copy()

    def settle(self) -> None:
        """Stand for 1 s; remember the resting height and joint angles for reset()."""
        self.quad.reset(0.0, 0.0, 0.0)
        for _ in range(round(1.0 / self.physics_dt)):
            self.quad.command(self.quad.stand)
            p.stepSimulation(physicsClientId=self.client)
        self.quad.rest_z = float(self.quad.base_state()[0][2])
        self._rest_q = self.quad.joint_state()[0]

    def reset(self, x: float, y: float, yaw: float) -> None:
        self.quad.reset(x, y, yaw)
        for j, q in zip(self.quad.joints, self._rest_q, strict=True):
            p.resetJointState(self.quad.body, j, float(q), 0.0, physicsClientId=self.client)
        self.quad.command(self.quad.stand)
        self.low.reset()
        self._tick = 0

    def apply_action(self, action: np.ndarray) -> None:
        if self._tick % self.substeps == 0:  # a new task step: fix the waypoint in the world frame
            s = self.state()
            c, si = math.cos(s.yaw), math.sin(s.yaw)
            wx, wy = WAYPOINT_SCALE * float(action[0]), WAYPOINT_SCALE * float(action[1])
            self._waypoint = np.array([s.x + c * wx - si * wy, s.y + si * wx + c * wy])
        if self._tick % CONTROL_SUBSTEPS == 0:  # the servo targets hold until the next control step
            self._targets = self.low.targets(self.low.observation(self._waypoint))
            self.quad.command(self._targets)
        self._tick += 1

    def fallen(self) -> bool:
        """True when the base is below 0.18 m or tilted more than 0.7 rad (the low level's fall criterion)."""
        return self.low.fallen()

    def state(self) -> PlanarState:
        (x, y, _), orn = p.getBasePositionAndOrientation(self.quad.body, physicsClientId=self.client)
        (vx, vy, _), (_, _, yaw_rate) = p.getBaseVelocity(self.quad.body, physicsClientId=self.client)
        qx, qy, qz, qw = orn
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        return PlanarState(x, y, yaw, vx, vy, yaw_rate)
