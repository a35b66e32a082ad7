"""The interface every robot of a goal task implements.

A robot owns its PyBullet bodies in one client and knows how to turn a normalised 2-D action into motor commands.
The task owns the simulation loop: per environment step it calls `apply_action` and `stepSimulation` `substeps`
times, then reads `state()`. Everything the task needs about the robot (pose, planar velocity, sensor ranges) goes
through this class, so a new robot (e.g. Doggo with a low-level policy inside `apply_action`) is one subclass.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import ClassVar, NamedTuple

import numpy as np
import pybullet as p


class PlanarState(NamedTuple):
    """Pose and velocity in the world frame: position (m), yaw (rad, wrapped to [-pi, pi)), velocity (m/s), yaw rate."""

    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    yaw_rate: float


class Robot(ABC):
    """Base class of goal-task robots. Subclasses set the class constants and build their bodies in __init__."""

    name: ClassVar[str]
    radius: ClassVar[float]  # body radius (m), used to keep the robot body off hazards at start
    physics_dt: ClassVar[float] = 0.01  # PyBullet fixed time step (s)
    substeps: ClassVar[int] = 2  # physics steps per environment step
    # Sensor ranges: the accelerometer, velocimeter and gyro saturate at these values (the observation bounds).
    accel_range: ClassVar[float]  # m/s^2
    speed_range: ClassVar[float]  # m/s
    yaw_rate_range: ClassVar[float]  # rad/s

    def __init__(self, client: int) -> None:
        self.client = client

    @classmethod
    def control_dt(cls) -> float:
        """Seconds of simulated time per environment step."""
        return cls.physics_dt * cls.substeps

    def settle(self) -> None:
        """Called once after construction, before the task saves the initial simulation state (default: nothing)."""
        return None

    @abstractmethod
    def reset(self, x: float, y: float, yaw: float) -> None:
        """Put the robot at rest at (x, y) with heading yaw."""

    @abstractmethod
    def apply_action(self, action: np.ndarray) -> None:
        """Set motor commands for the next physics step from a finite action in [-1, 1]^2."""

    @abstractmethod
    def state(self) -> PlanarState:
        """Read the current pose and velocity from the simulation."""


def rest_pose(body: int, client: int, steps: int) -> tuple[float, tuple[float, float]]:
    """Step the simulation ``steps`` times (motors already commanded to hold) and return the body's resting
    height and (pitch, roll), for wheeled robots whose ``reset`` puts them down at rest."""
    for _ in range(steps):
        p.stepSimulation(physicsClientId=client)
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=client)
    roll, pitch, _ = p.getEulerFromQuaternion(orn)
    return pos[2], (pitch, roll)


def place_at_rest(body: int, client: int, x: float, y: float, yaw: float, rest_z: float,
                  rest_pitch_roll: tuple[float, float], joints: Sequence[int]) -> None:
    """Put a wheeled body at (x, y, yaw) in its resting height and tilt, with zero velocities everywhere."""
    pitch, roll = rest_pitch_roll
    orn = p.getQuaternionFromEuler([roll, pitch, yaw])
    p.resetBasePositionAndOrientation(body, [x, y, rest_z], orn, physicsClientId=client)
    p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=client)
    for j in joints:
        p.resetJointState(body, j, 0.0, 0.0, physicsClientId=client)
