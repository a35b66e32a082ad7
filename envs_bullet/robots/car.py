"""Car: a differential-drive body with two driven wheels and a frictionless rear caster, on real contacts.

Chassis box 0.2 x 0.14 x 0.05 m (1 kg), wheels radius WHEEL_RADIUS on revolute joints TRACK apart, a caster ball at
the rear with zero friction. Wheels collide as spheres (one stable contact point each) and are drawn as cylinders.
Action a = (left, right) in [-1, 1]^2: wheel speed servos towards WHEEL_SPEED * a rad/s, torque limited to
WHEEL_TORQUE N m. Rolling without slip gives

    forward speed  v = WHEEL_RADIUS * WHEEL_SPEED * (a_l + a_r) / 2    (top speed 1 m/s)
    yaw rate       w = WHEEL_RADIUS * WHEEL_SPEED * (a_r - a_l) / TRACK (at most 10 rad/s, spinning in place)
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from envs_bullet.robots.base import PlanarState, Robot, place_at_rest, rest_pose

WHEEL_RADIUS = 0.04  # m
TRACK = 0.2  # m between the wheel contact points
WHEEL_SPEED = 25.0  # rad/s at |a| = 1, i.e. 1 m/s at the rim
WHEEL_TORQUE = 0.06  # N m per wheel (1.5 N of traction each)
WHEEL_FRICTION = 0.5  # wheel-floor lateral friction (PyBullet's default); the floor's is 1.0
CHASSIS_FRICTION = 1.0  # only matters if the chassis touches the floor
CHASSIS_HALF = (0.1, 0.07, 0.025)
CHASSIS_MASS = 1.0
WHEEL_MASS = 0.1
CASTER_RADIUS = 0.02
CASTER_MASS = 0.05
LEFT, RIGHT, CASTER = 0, 1, 2  # link indices


class CarRobot(Robot):
    name = "car"
    radius = 0.12  # half the chassis diagonal
    accel_range = 20.0
    speed_range = 2.0
    yaw_rate_range = 15.0

    def __init__(self, client: int) -> None:
        super().__init__(client)
        c = client
        chassis_col = p.createCollisionShape(p.GEOM_BOX, halfExtents=CHASSIS_HALF, physicsClientId=c)
        chassis_vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=CHASSIS_HALF, rgbaColor=[0.85, 0.15, 0.15, 1], physicsClientId=c
        )
        wheel_col = p.createCollisionShape(p.GEOM_SPHERE, radius=WHEEL_RADIUS, physicsClientId=c)
        wheel_vis = p.createVisualShape(
            p.GEOM_CYLINDER, radius=WHEEL_RADIUS, length=0.02, rgbaColor=[0.1, 0.1, 0.1, 1],
            visualFrameOrientation=p.getQuaternionFromEuler([math.pi / 2, 0, 0]), physicsClientId=c,
        )
        caster_col = p.createCollisionShape(p.GEOM_SPHERE, radius=CASTER_RADIUS, physicsClientId=c)
        caster_vis = p.createVisualShape(
            p.GEOM_SPHERE, radius=CASTER_RADIUS, rgbaColor=[0.5, 0.5, 0.5, 1], physicsClientId=c
        )
        half_track = TRACK / 2.0
        self.body = p.createMultiBody(
            baseMass=CHASSIS_MASS,
            baseCollisionShapeIndex=chassis_col,
            baseVisualShapeIndex=chassis_vis,
            basePosition=[0, 0, WHEEL_RADIUS],
            linkMasses=[WHEEL_MASS, WHEEL_MASS, CASTER_MASS],
            linkCollisionShapeIndices=[wheel_col, wheel_col, caster_col],
            linkVisualShapeIndices=[wheel_vis, wheel_vis, caster_vis],
            linkPositions=[[0.04, half_track, 0], [0.04, -half_track, 0], [-0.08, 0, CASTER_RADIUS - WHEEL_RADIUS]],
            linkOrientations=[[0, 0, 0, 1]] * 3,
            linkInertialFramePositions=[[0, 0, 0]] * 3,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 3,
            linkParentIndices=[0, 0, 0],
            linkJointTypes=[p.JOINT_REVOLUTE, p.JOINT_REVOLUTE, p.JOINT_FIXED],
            linkJointAxis=[[0, 1, 0], [0, 1, 0], [0, 0, 1]],
            physicsClientId=c,
        )
        # PyBullet (3.2.7) applies a changeDynamics call that sets linearDamping/angularDamping to the base, whatever
        # link it names; so damping, a property of the whole body, is set once on the base, apart from friction.
        p.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0, lateralFriction=CHASSIS_FRICTION,
                         rollingFriction=0.0, spinningFriction=0.0, physicsClientId=c)
        for wheel in (LEFT, RIGHT):
            p.changeDynamics(self.body, wheel, lateralFriction=WHEEL_FRICTION, physicsClientId=c)
        p.changeDynamics(
            self.body, CASTER, lateralFriction=0.0, rollingFriction=0.0, spinningFriction=0.0, physicsClientId=c
        )
        self._rest_z = WHEEL_RADIUS
        self._rest_pitch_roll = (0.0, 0.0)

    def settle(self) -> None:
        """Let the car come to rest on the floor (1 s) and remember its resting height and tilt for reset()."""
        self.reset(0.0, 0.0, 0.0)
        p.setJointMotorControlArray(
            self.body, [LEFT, RIGHT], p.VELOCITY_CONTROL, targetVelocities=[0.0, 0.0],
            forces=[WHEEL_TORQUE, WHEEL_TORQUE], physicsClientId=self.client,
        )
        self._rest_z, self._rest_pitch_roll = rest_pose(self.body, self.client, round(1.0 / self.physics_dt))

    def reset(self, x: float, y: float, yaw: float) -> None:
        place_at_rest(self.body, self.client, x, y, yaw, self._rest_z, self._rest_pitch_roll, (LEFT, RIGHT))

    def apply_action(self, action: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self.body, [LEFT, RIGHT], p.VELOCITY_CONTROL,
            targetVelocities=[WHEEL_SPEED * float(action[0]), WHEEL_SPEED * float(action[1])],
            forces=[WHEEL_TORQUE, WHEEL_TORQUE], physicsClientId=self.client,
        )

    def state(self) -> PlanarState:
        (x, y, _), orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        (vx, vy, _), (_, _, yaw_rate) = p.getBaseVelocity(self.body, physicsClientId=self.client)
        # yaw of the heading (body x axis projected on the floor), from the quaternion (qx, qy, qz, qw)
        qx, qy, qz, qw = orn
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        return PlanarState(x, y, yaw, vx, vy, yaw_rate)
