"""The Doggo low-level policy: walk the A1 to a 2-D waypoint given in the body frame (paper section V-A).

A residual policy on top of the trot gait generator (envs_bullet.doggo.quadruped). Every control step (50 Hz):

    (f0, w0) = waypoint controller:  f0 = clip(d / 0.5, 0, 1) max(0, cos b)^2,  w0 = clip(2 b, -1, 1)
               (d, b: distance and bearing of the waypoint in the body frame)
    a ~ pi(.|o)  in R^14 (the policy mean at deployment)
    q* = gait(clip(f0 + 0.3 a_0, 0, 1), clip(w0 + 0.3 a_1, -1, 1)) + 0.1 a_{2:14}     (joint targets, rad)

The observation o (24-D) is [waypoint (body frame, clipped to 2 m), roll, pitch, body angular velocity (3), body
linear velocity (3), gait phase (sin, cos), joint angles - standing pose (12)], normalised by the running
statistics saved with the weights. Trained with the project's TRPO by `python -m sgpo_diff.train_doggo_lowlevel`.
"""

from __future__ import annotations

import math
from importlib import resources
from typing import Any

import numpy as np
import pybullet as p

from envs_bullet.doggo.quadruped import Quadruped, TrotGait
from envs_bullet.task_base import to_body

PHYSICS_DT = 0.01  # s
CONTROL_SUBSTEPS = 2  # physics steps per control step
CONTROL_DT = PHYSICS_DT * CONTROL_SUBSTEPS  # 0.02 s, 50 Hz
OBS_DIM, ACT_DIM = 24, 14
COMMAND_RESIDUAL, JOINT_RESIDUAL = 0.3, 0.1
FALL_Z, FALL_TILT = 0.18, 0.7  # fallen: base below 0.18 m or |roll| or |pitch| above 0.7 rad
REACH_RADIUS = 0.2  # m
WEIGHTS = "doggo_lowlevel.npz"


def waypoint_command(rel: np.ndarray) -> tuple[float, float]:
    """The hand-written part: forward fraction and turn command towards a body-frame waypoint."""
    d, b = math.hypot(rel[0], rel[1]), math.atan2(rel[1], rel[0])
    forward = min(d / 0.5, 1.0) * max(0.0, math.cos(b)) ** 2
    return forward, min(max(2.0 * b, -1.0), 1.0)


class MLPPolicy:
    """The deterministic low-level policy in numpy: a = mu(normalise(o)), from saved arrays (Linear/Tanh MLP)."""

    def __init__(self, arrays: dict[str, np.ndarray]) -> None:
        n = int(arrays["num_layers"])
        self.layers = [(arrays[f"w{i}"].astype(np.float64), arrays[f"b{i}"].astype(np.float64)) for i in range(n)]
        self.mean, self.std = arrays["obs_mean"], np.sqrt(arrays["obs_var"] + 1e-8)

    @classmethod
    def load(cls, path: str | None = None) -> MLPPolicy:
        """The shipped weights (envs_bullet/assets/doggo_lowlevel.npz) or the .npz at `path`."""
        if path is None:
            with resources.as_file(resources.files("envs_bullet") / "assets" / WEIGHTS) as f:
                if not f.exists():
                    raise FileNotFoundError(f"{f} is missing; run `python -m sgpo_diff.train_doggo_lowlevel`")
                return cls(dict(np.load(f)))
        return cls(dict(np.load(path)))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.clip((obs - self.mean) / self.std, -10.0, 10.0)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                x = np.tanh(x)
        return x


class LowLevel:
    """Low-level observation and joint targets for one Quadruped; `policy=None` runs the gait generator alone."""

    def __init__(self, quad: Quadruped, policy: MLPPolicy | None) -> None:
        self.quad, self.policy = quad, policy
        self.gait = TrotGait(CONTROL_DT)

    def reset(self) -> None:
        self.gait.reset()

    def observation(self, waypoint_world: np.ndarray) -> np.ndarray:
        """The 24-D observation (module docstring), in plain floats: numpy's per-call cost is larger than the maths."""
        quad = self.quad
        pos, orn, vel, ang = quad.base_state_quat()
        roll, pitch, yaw = p.getEulerFromQuaternion(orn)
        rx, ry = to_body(yaw, waypoint_world[0] - pos[0], waypoint_world[1] - pos[1])
        dist = math.hypot(rx, ry)
        if dist > 2.0:
            rx, ry = rx * 2.0 / dist, ry * 2.0 / dist
        r = p.getMatrixFromQuaternion(orn)  # R row-major (body -> world); the body-frame vector is R^T v
        body = [r[i] * v[0] + r[3 + i] * v[1] + r[6 + i] * v[2] for v in (ang, vel) for i in range(3)]
        states = p.getJointStates(quad.body, quad.joints, physicsClientId=quad.client)
        phase = self.gait.phase
        return np.array([rx, ry, roll, pitch, *body, math.sin(phase), math.cos(phase),
                         *[st[0] - q0 for st, q0 in zip(states, quad.stand_list)]])

    def targets(self, obs: np.ndarray, action: np.ndarray | None = None) -> np.ndarray:
        """Joint targets from the residual `action` (default: the policy's mean; zeros without a policy)."""
        if action is None:
            action = self.policy(obs) if self.policy is not None else np.zeros(ACT_DIM)
        f0, w0 = waypoint_command(obs[:2])
        forward = min(max(f0 + COMMAND_RESIDUAL * float(action[0]), 0.0), 1.0)
        turn = min(max(w0 + COMMAND_RESIDUAL * float(action[1]), -1.0), 1.0)
        return self.gait.targets(forward, turn) + JOINT_RESIDUAL * np.asarray(action[2:14])

    def fallen(self) -> bool:
        pos, rpy, _, _ = self.quad.base_state()
        return pos[2] < FALL_Z or abs(rpy[0]) > FALL_TILT or abs(rpy[1]) > FALL_TILT


def make_sim() -> tuple[int, Quadruped]:
    """A DIRECT client with a floor (friction 1) and the A1 standing, physics as in DoggoGoal."""
    c = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=c)
    p.setPhysicsEngineParameter(fixedTimeStep=PHYSICS_DT, numSubSteps=0, numSolverIterations=10,
                                deterministicOverlappingPairs=1, physicsClientId=c)
    floor = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c), physicsClientId=c)
    p.changeDynamics(floor, -1, lateralFriction=1.0, physicsClientId=c)
    return c, Quadruped(c)


class WaypointEnv:
    """Training/evaluation episodes for the low level: reach successive 1 m waypoints at random bearings.

    reset(rng): random yaw, standing; a waypoint 1 m away at a bearing ~ U(-pi, pi). step(action) runs one
    control step; reward = 10 (d[t-1] - d[t]) + 1[d <= REACH_RADIUS] - 5 * 1[fallen]; on reaching, a new waypoint
    is drawn; the episode terminates on a fall.
    """

    def __init__(self) -> None:
        self.client, self.quad = make_sim()
        self.low = LowLevel(self.quad, None)
        self._state = p.saveState(physicsClientId=self.client)
        self.rng = np.random.default_rng(0)
        self.waypoint = np.zeros(2)
        self.dist = 0.0

    def _new_waypoint(self) -> None:
        pos, rpy, _, _ = self.quad.base_state()
        bearing = rpy[2] + self.rng.uniform(-math.pi, math.pi)
        self.waypoint = pos[:2] + np.array([math.cos(bearing), math.sin(bearing)])
        self.dist = 1.0

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        self.rng = rng
        p.restoreState(self._state, physicsClientId=self.client)
        self.quad.reset(0.0, 0.0, float(rng.uniform(-math.pi, math.pi)))
        self.low.reset()
        for _ in range(20):  # 0.1 s to land on the feet
            self.quad.command(self.quad.stand)
            p.stepSimulation(physicsClientId=self.client)
        self._new_waypoint()
        return self.low.observation(self.waypoint)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, dict[str, Any]]:
        obs = self.low.observation(self.waypoint)
        q = self.low.targets(obs, action)
        for _ in range(CONTROL_SUBSTEPS):
            self.quad.command(q)
            p.stepSimulation(physicsClientId=self.client)
        pos = self.quad.base_state()[0]
        d = math.hypot(self.waypoint[0] - pos[0], self.waypoint[1] - pos[1])
        reward, reached = 10.0 * (self.dist - d), d <= REACH_RADIUS
        self.dist = d
        if reached:
            reward += 1.0
            self._new_waypoint()
        fallen = self.low.fallen()
        if fallen:
            reward -= 5.0
        return self.low.observation(self.waypoint), reward, fallen, {"reached": reached}

    def close(self) -> None:
        p.disconnect(physicsClientId=self.client)


def waypoint_success(policy: MLPPolicy | None, trials: int = 20, budget: int = 300, seed: int = 1000
                     ) -> dict[str, float]:
    """The low-level quality measure: over `trials` random starts (seeds seed .. seed + trials - 1), the fraction
    of 1 m waypoints reached (d <= REACH_RADIUS) within `budget` control steps (6 s), the falls, and the mean
    number of steps of the reached ones. The deterministic policy (its mean) is used."""
    env = WaypointEnv()
    env.low.policy = policy
    reached, falls, steps = 0, 0, []
    try:
        for trial in range(trials):
            obs = env.reset(np.random.default_rng(seed + trial))
            for t in range(1, budget + 1):
                obs, _, fallen, info = env.step(env.low.policy(obs) if policy is not None else np.zeros(ACT_DIM))
                if info["reached"]:
                    reached += 1
                    steps.append(t)
                    break
                if fallen:
                    falls += 1
                    break
    finally:
        env.close()
    return {"success_rate": reached / trials, "falls": falls, "trials": trials,
            "mean_steps": float(np.mean(steps)) if steps else math.nan}
