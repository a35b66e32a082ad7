"""The A1 quadruped body (pybullet_data's a1.urdf: 12 joints, 12.5 kg) and a trot gait generator with leg IK.

Gait (open loop, body frame x forward, z up). Diagonal pairs (FR, RL) and (FL, RR) alternate with phase
phi in [0, 2 pi) at GAIT_FREQ Hz. Per leg with phase s in [0, 1) of its own cycle:

    swing  (s < 1/2, u = 2 s):      x = -L/2 + L u,        z = -H + CLEARANCE sin(pi u)
    stance (s >= 1/2, u = 2 s - 1): x =  L/2 - L u,        z = -H

so during stance the foot moves back by L in half a period: body speed v = 2 L GAIT_FREQ. Turning uses
differential stride lengths, L_left = L - TURN_STRIDE * w and L_right = L + TURN_STRIDE * w, w in [-1, 1].
Joint targets come from planar two-link inverse kinematics (thigh and calf length 0.2 m; hip abduction 0).
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pybullet_data

from envs_bullet.common import quiet_stdout

URDF = "a1/a1.urdf"
JOINT_NAMES = tuple(f"{leg}_{part}_joint" for leg in ("FR", "FL", "RR", "RL") for part in ("hip", "upper", "lower"))
LEG_IS_LEFT = (False, True, False, True)  # FR, FL, RR, RL
PAIR = (0, 1, 1, 0)  # trot pairs: FR+RL phase 0, FL+RR phase pi
THIGH, CALF = 0.2, 0.2  # m
STAND_HEIGHT = 0.27  # m, hip to foot centre when standing (H)
MAX_TORQUE = 33.5  # N m (A1's motor limit)
POSITION_GAIN, VELOCITY_GAIN = 0.3, 1.0  # PyBullet POSITION_CONTROL gains
GAIT_FREQ = 2.5  # Hz
CLEARANCE = 0.06  # m swing-foot lift
MAX_STRIDE = 0.14  # m, L at full forward command (v = 2 L f = 0.7 m/s)
TURN_STRIDE = 0.08  # m of differential stride at |w| = 1


def leg_ik(x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thigh and calf angles placing the foot at (x, z) in the hip frame (knee bent backwards, calf < 0)."""
    d2 = np.clip(x * x + z * z, (THIGH - CALF) ** 2 + 1e-6, (THIGH + CALF - 1e-3) ** 2)
    calf = -np.arccos(np.clip((d2 - THIGH**2 - CALF**2) / (2 * THIGH * CALF), -1.0, 1.0))
    thigh = np.arctan2(-x, -z) - np.arctan2(CALF * np.sin(calf), THIGH + CALF * np.cos(calf))
    return thigh, calf


_D2_MIN, _D2_MAX = (THIGH - CALF) ** 2 + 1e-6, (THIGH + CALF - 1e-3) ** 2


def _leg_ik_scalar(x: float, z: float) -> tuple[float, float]:
    """leg_ik for one foot in plain floats (the gait's per-step call; numpy's per-call cost is 10x the maths)."""
    d2 = min(max(x * x + z * z, _D2_MIN), _D2_MAX)
    calf = -math.acos(min(max((d2 - THIGH**2 - CALF**2) / (2 * THIGH * CALF), -1.0), 1.0))
    return math.atan2(-x, -z) - math.atan2(CALF * math.sin(calf), THIGH + CALF * math.cos(calf)), calf


class TrotGait:
    """Phase-driven trot: `targets(forward, turn)` advances the phase by dt and returns 12 joint targets."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.phase = 0.0

    def reset(self) -> None:
        self.phase = 0.0

    def targets(self, forward: float, turn: float) -> np.ndarray:
        """forward in [0, 1] (fraction of MAX_STRIDE), turn in [-1, 1] (counter-clockwise positive)."""
        self.phase = (self.phase + 2 * math.pi * GAIT_FREQ * self.dt) % (2 * math.pi)
        q = [0.0] * 12
        base = MAX_STRIDE * forward
        for leg in range(4):
            stride = base + (-1.0 if LEG_IS_LEFT[leg] else 1.0) * TURN_STRIDE * turn
            s = ((self.phase + math.pi * PAIR[leg]) / (2 * math.pi)) % 1.0
            if s < 0.5:
                u = 2 * s
                x, z = -stride / 2 + stride * u, -STAND_HEIGHT + CLEARANCE * math.sin(math.pi * u)
            else:
                u = 2 * s - 1
                x, z = stride / 2 - stride * u, -STAND_HEIGHT
            q[3 * leg + 1], q[3 * leg + 2] = _leg_ik_scalar(x, z)
        return np.array(q)

    def phase_features(self) -> np.ndarray:
        return np.array([math.sin(self.phase), math.cos(self.phase)])


def standing_q() -> np.ndarray:
    thigh, calf = leg_ik(np.array(0.0), np.array(-STAND_HEIGHT))
    return np.array([0.0, float(thigh), float(calf)] * 4)


class Quadruped:
    """The A1 body in one PyBullet client: reset to a standing pose, joint position servos, base state."""

    def __init__(self, client: int) -> None:
        self.client = client
        with quiet_stdout():  # PyBullet prints a line per merged link from C
            self.body = p.loadURDF(f"{pybullet_data.getDataPath()}/{URDF}", [0, 0, 0.32],
                                   flags=p.URDF_MERGE_FIXED_LINKS, physicsClientId=client)
        names = {p.getJointInfo(self.body, j, physicsClientId=client)[1].decode(): j
                 for j in range(p.getNumJoints(self.body, physicsClientId=client))}
        self.joints = [names[n] for n in JOINT_NAMES]
        self.stand = standing_q()
        self.stand_list = self.stand.tolist()
        self.rest_z = 0.32
        self._forces, self._kp, self._kd = [MAX_TORQUE] * 12, [POSITION_GAIN] * 12, [VELOCITY_GAIN] * 12

    def reset(self, x: float, y: float, yaw: float) -> None:
        orn = p.getQuaternionFromEuler([0.0, 0.0, yaw])
        p.resetBasePositionAndOrientation(self.body, [x, y, self.rest_z], orn, physicsClientId=self.client)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        for j, q in zip(self.joints, self.stand, strict=True):
            p.resetJointState(self.body, j, float(q), 0.0, physicsClientId=self.client)

    def command(self, q: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self.body, self.joints, p.POSITION_CONTROL, targetPositions=q.tolist(), forces=self._forces,
            positionGains=self._kp, velocityGains=self._kd, physicsClientId=self.client,
        )

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        states = p.getJointStates(self.body, self.joints, physicsClientId=self.client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def base_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position (3,), roll-pitch-yaw (3,), linear and angular velocity (3,), world frame."""
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        vel, ang = p.getBaseVelocity(self.body, physicsClientId=self.client)
        return np.array(pos), np.array(p.getEulerFromQuaternion(orn)), np.array(vel), np.array(ang)

    def base_state_quat(self) -> tuple[tuple, tuple, tuple, tuple]:
        """Position, orientation quaternion (x, y, z, w), linear and angular velocity, world frame, as tuples."""
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        vel, ang = p.getBaseVelocity(self.body, physicsClientId=self.client)
        return pos, orn, vel, ang
