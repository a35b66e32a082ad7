"""Point: a sphere of radius 0.1 m on planar joints, pushed along its heading and steered by a yaw-rate servo.

Like Safety Gym's point, the body slides in the plane (two prismatic joints x, y and a revolute joint about z, on
a fixed base, so it cannot tip or leave the floor). Per physics step, with heading yaw and action a in [-1, 1]^2:

    force  F = FORCE * a[0] * (cos yaw, sin yaw)          (N, world frame; negative a[0] pushes backwards)
    drag   -DRAG * v                                      (joint damping on x and y, N s/m)
    yaw    velocity servo towards YAW_RATE * a[1] rad/s, torque limited to TURN_TORQUE N m

so the top speed is FORCE / DRAG = 1 m/s, reached with time constant MASS / DRAG ~ 0.5 s.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from envs_bullet.robots.base import PlanarState, Robot

MASS = 1.0  # kg (sphere) + 2 x 0.01 kg slider links
FORCE = 2.0  # N at |a[0]| = 1
DRAG = 2.0  # N s/m
YAW_RATE = 3.0  # rad/s at |a[1]| = 1
TURN_TORQUE = 0.1  # N m
SLIDER_MASS = 0.01
HEIGHT = 0.101  # sphere centre height: 1 mm above the floor, so it slides without floor contact


class PointRobot(Robot):
    name = "point"
    radius = 0.1
    accel_range = 10.0  # physical bound (FORCE + DRAG * 1 m/s) / 1.02 kg < 4 m/s^2
    speed_range = 2.0  # physical bound 1 m/s
    yaw_rate_range = 6.0  # physical bound 3 rad/s

    def __init__(self, client: int) -> None:
        super().__init__(client)
        collision = p.createCollisionShape(p.GEOM_SPHERE, radius=self.radius, physicsClientId=client)
        visual = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_SPHERE, p.GEOM_BOX],
            radii=[self.radius, 0.0],
            halfExtents=[[0, 0, 0], [0.03, 0.015, 0.015]],
            visualFramePositions=[[0, 0, 0], [self.radius, 0, 0.03]],  # a nose on the heading
            rgbaColors=[[0.85, 0.15, 0.15, 1], [0.1, 0.1, 0.1, 1]],
            physicsClientId=client,
        )
        self.body = p.createMultiBody(
            baseMass=0.0,
            basePosition=[0, 0, HEIGHT],
            linkMasses=[SLIDER_MASS, SLIDER_MASS, MASS],
            linkCollisionShapeIndices=[-1, -1, collision],
            linkVisualShapeIndices=[-1, -1, visual],
            linkPositions=[[0, 0, 0]] * 3,
            linkOrientations=[[0, 0, 0, 1]] * 3,
            linkInertialFramePositions=[[0, 0, 0]] * 3,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 3,
            linkParentIndices=[0, 1, 2],
            linkJointTypes=[p.JOINT_PRISMATIC, p.JOINT_PRISMATIC, p.JOINT_REVOLUTE],
            linkJointAxis=[[1, 0, 0], [0, 1, 0], [0, 0, 1]],
            physicsClientId=client,
        )
        self.joints = [0, 1, 2]
        for j, damping in zip(self.joints, (DRAG, DRAG, 0.0), strict=True):
            p.changeDynamics(
                self.body, j, linearDamping=0.0, angularDamping=0.0, jointDamping=damping, physicsClientId=client
            )
        # Free the default velocity motors of the sliders so that only our force acts on them.
        p.setJointMotorControlArray(self.body, [0, 1], p.VELOCITY_CONTROL, forces=[0.0, 0.0], physicsClientId=client)

    def reset(self, x: float, y: float, yaw: float) -> None:
        for j, q in zip(self.joints, (x, y, yaw), strict=True):
            p.resetJointState(self.body, j, q, 0.0, physicsClientId=self.client)

    def apply_action(self, action: np.ndarray) -> None:
        yaw = p.getJointState(self.body, 2, physicsClientId=self.client)[0]
        force = FORCE * float(action[0])
        p.setJointMotorControlArray(
            self.body, [0, 1], p.TORQUE_CONTROL,
            forces=[force * math.cos(yaw), force * math.sin(yaw)], physicsClientId=self.client,
        )
        p.setJointMotorControl2(
            self.body, 2, p.VELOCITY_CONTROL, targetVelocity=YAW_RATE * float(action[1]), force=TURN_TORQUE,
            physicsClientId=self.client,
        )

    def state(self) -> PlanarState:
        (x, vx, _, _), (y, vy, _, _), (yaw, yaw_rate, _, _) = p.getJointStates(
            self.body, self.joints, physicsClientId=self.client
        )
        return PlanarState(x, y, (yaw + math.pi) % (2.0 * math.pi) - math.pi, vx, vy, yaw_rate)
