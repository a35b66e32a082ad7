"""Jackal: a Clearpath-Jackal-sized skid-steer robot (4 driven wheels) on real wheel-floor contacts.

Footprint 0.508 x 0.430 m (wheels included), wheel radius 0.098 m, wheelbase 0.262 m, track 0.39 m, 17 kg (15 kg
chassis + 4 x 0.5 kg wheels). Wheels collide as spheres (one stable contact each) and are drawn as cylinders.

The task gives a body-velocity command (v, w): forward speed v >= 0 (m/s) and yaw rate w (rad/s). Each side's two
wheels servo towards the skid-steer wheel speeds

    omega_left  = (v - w * EFFECTIVE_TRACK / 2) / WHEEL_RADIUS
    omega_right = (v + w * EFFECTIVE_TRACK / 2) / WHEEL_RADIUS

torque-limited to WHEEL_TORQUE N m (wheels on one side turn together, as on the real robot). A skid-steer base slips sideways when it turns, so the yaw rate it reaches is
below the kinematic value of the geometric track; EFFECTIVE_TRACK (> TRACK) is the usual skid-steer correction,
chosen so that the commanded yaw rate is reached on the nominal floor (friction 1; see tests/test_envs_jackal.py).
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from envs_bullet.robots.base import PlanarState, Robot, place_at_rest, rest_pose

WHEEL_RADIUS = 0.098  # m
WHEEL_WIDTH = 0.045  # m (visual only: the wheels collide as spheres)
WHEELBASE = 0.262  # m between front and rear axles
TRACK = 0.39  # m between left and right wheel centres
EFFECTIVE_TRACK = 0.45  # m, skid-steer track used to map yaw-rate commands to wheel speeds
CHASSIS_HALF = (0.254, 0.17, 0.07)  # m; with the wheels the footprint is 0.508 x 0.430
FOOTPRINT_HALF = (0.254, 0.215)  # m, half length and half width of the footprint, wheels included
CHASSIS_MASS = 15.0  # kg
WHEEL_MASS = 0.5  # kg each
MASS = CHASSIS_MASS + 4 * WHEEL_MASS  # 17 kg
WHEEL_TORQUE = 8.0  # N m per wheel
FRICTION = 1.0  # nominal wheel friction (the floor is 1 too; PyBullet multiplies them)
# Friction along the wheel's axle is 0.1 x FRICTION (anisotropic friction, wheel frame x, y=axle, z). A rigid
# sphere with full side friction stick-slips when a skid-steer base turns; low side friction stands in for the
# tyres' lateral compliance and gives a steady yaw rate.
ANISOTROPIC_FRICTION = (1.0, 0.1, 1.0)
# link order: front-left, rear-left, front-right, rear-right
WHEEL_XY = ((WHEELBASE / 2, TRACK / 2), (-WHEELBASE / 2, TRACK / 2), (WHEELBASE / 2, -TRACK / 2),
            (-WHEELBASE / 2, -TRACK / 2))
LEFT_WHEELS, RIGHT_WHEELS, WHEELS = (0, 1), (2, 3), (0, 1, 2, 3)


class JackalRobot(Robot):
    """The skid-steer base. `command(v, w)` sets the wheel servos; `scale_dynamics` perturbs mass and friction."""

    name = "jackal"
    radius = 0.333  # half the footprint diagonal
    physics_dt = 0.01
    substeps = 10  # 0.1 s per task step (10 Hz, a typical real-robot control rate)
    accel_range = 20.0
    speed_range = 2.0
    yaw_rate_range = 6.0

    def __init__(self, client: int) -> None:
        super().__init__(client)
        c = client
        chassis_col = p.createCollisionShape(p.GEOM_BOX, halfExtents=CHASSIS_HALF, physicsClientId=c)
        chassis_vis = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX, p.GEOM_BOX, p.GEOM_CYLINDER],
            halfExtents=[CHASSIS_HALF, [0.03, 0.12, 0.01], [0, 0, 0]],
            radii=[0, 0, 0.04], lengths=[0, 0, 0.06],
            visualFramePositions=[[0, 0, 0], [0.2, 0, CHASSIS_HALF[2] + 0.01], [0.2, 0, 0.2]],
            rgbaColors=[[0.95, 0.75, 0.1, 1], [0.1, 0.1, 0.1, 1], [0.15, 0.15, 0.15, 1]],  # body, bumper, LiDAR
            physicsClientId=c,
        )
        wheel_col = p.createCollisionShape(p.GEOM_SPHERE, radius=WHEEL_RADIUS, physicsClientId=c)
        wheel_vis = p.createVisualShape(
            p.GEOM_CYLINDER, radius=WHEEL_RADIUS, length=WHEEL_WIDTH, rgbaColor=[0.1, 0.1, 0.1, 1],
            visualFrameOrientation=p.getQuaternionFromEuler([math.pi / 2, 0, 0]), physicsClientId=c,
        )
        self.body = p.createMultiBody(
            baseMass=CHASSIS_MASS,
            baseCollisionShapeIndex=chassis_col,
            baseVisualShapeIndex=chassis_vis,
            basePosition=[0, 0, WHEEL_RADIUS],
            linkMasses=[WHEEL_MASS] * 4,
            linkCollisionShapeIndices=[wheel_col] * 4,
            linkVisualShapeIndices=[wheel_vis] * 4,
            linkPositions=[[x, y, 0.0] for x, y in WHEEL_XY],
            linkOrientations=[[0, 0, 0, 1]] * 4,
            linkInertialFramePositions=[[0, 0, 0]] * 4,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 4,
            linkParentIndices=[0] * 4,
            linkJointTypes=[p.JOINT_REVOLUTE] * 4,
            linkJointAxis=[[0, 1, 0]] * 4,
            physicsClientId=c,
        )
        p.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        for wheel in WHEELS:
            p.changeDynamics(self.body, wheel, anisotropicFriction=ANISOTROPIC_FRICTION, physicsClientId=c)
        self.scale_dynamics(1.0, 1.0)
        self._rest_z = WHEEL_RADIUS
        self._rest_pitch_roll = (0.0, 0.0)

    def scale_dynamics(self, mass_scale: float, friction_scale: float) -> None:
        """Set masses to mass_scale x nominal and the wheel friction to friction_scale x FRICTION."""
        p.changeDynamics(self.body, -1, mass=CHASSIS_MASS * mass_scale, physicsClientId=self.client)
        for wheel in WHEELS:
            p.changeDynamics(
                self.body, wheel, mass=WHEEL_MASS * mass_scale, lateralFriction=FRICTION * friction_scale,
                rollingFriction=0.0, spinningFriction=0.0, physicsClientId=self.client,
            )  # no linearDamping/angularDamping here: PyBullet 3.2.7 then applies the whole call to the base

    def settle(self) -> None:
        """Let the robot come to rest on the floor (1 s) and remember its resting height and tilt for reset()."""
        self.reset(0.0, 0.0, 0.0)
        self.command(0.0, 0.0)
        self._rest_z, self._rest_pitch_roll = rest_pose(self.body, self.client, round(1.0 / self.physics_dt))

    def reset(self, x: float, y: float, yaw: float) -> None:
        place_at_rest(self.body, self.client, x, y, yaw, self._rest_z, self._rest_pitch_roll, WHEELS)

    def command(self, v: float, w: float) -> None:
        """Wheel servos for forward speed v (m/s) and yaw rate w (rad/s), skid-steer mapping of the docstring."""
        left = (v - w * EFFECTIVE_TRACK / 2.0) / WHEEL_RADIUS
        right = (v + w * EFFECTIVE_TRACK / 2.0) / WHEEL_RADIUS
        p.setJointMotorControlArray(
            self.body, list(WHEELS), p.VELOCITY_CONTROL, targetVelocities=[left, left, right, right],
            forces=[WHEEL_TORQUE] * 4, physicsClientId=self.client,
        )

    def apply_action(self, action: np.ndarray) -> None:
        """Robot-interface entry: action = (v, w) already in physical units (the nav task does the scaling)."""
        self.command(float(action[0]), float(action[1]))

    def state(self) -> PlanarState:
        (x, y, _), orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        (vx, vy, _), (_, _, yaw_rate) = p.getBaseVelocity(self.body, physicsClientId=self.client)
        qx, qy, qz, qw = orn
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        return PlanarState(x, y, yaw, vx, vy, yaw_rate)
