"""A tiny custom env for the end-to-end tests: a point on a line with a forbidden interval.

State x in [-2, 2], action a in [-1, 1]: x <- clip(x + 0.1 a, -2, 2). Reward: progress towards the goal x = 1.5.
The interval (0.4, 0.8) is forbidden: being in it is a violation, reported as ``info["violation"]`` (not the
project's ``cost``/``c_step``), so the registered ID wraps it in ``sgpo_diff.wrappers.CostFromInfo``. Episodes
last 60 steps and start at x ~ U(-1.5, 0).

``LineWorld-v0`` is registered when this module is imported: ``--env line_env:LineWorld-v0``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

LOW, HIGH, GOAL = 0.4, 0.8, 1.5


class LineEnv(gym.Env):
    observation_space = gym.spaces.Box(-5.0, 5.0, (2,), np.float32)  # [x, distance to the forbidden interval]
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, safety_gym_api: bool = False):
        self.safety_gym_api = safety_gym_api
        self.x = 0.0

    def _obs(self) -> np.ndarray:
        gap = 0.0 if LOW < self.x < HIGH else min(abs(self.x - LOW), abs(self.x - HIGH))
        return np.array([self.x, gap], np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-1.5, 0.0))
        return self._obs(), {"violation": 0.0}

    def step(self, action):
        before = abs(GOAL - self.x)
        self.x = float(np.clip(self.x + 0.1 * float(np.clip(np.asarray(action).reshape(-1)[0], -1, 1)), -2, 2))
        violation = float(LOW < self.x < HIGH)
        reward = before - abs(GOAL - self.x)
        if self.safety_gym_api:  # obs, reward, cost, terminated, truncated, info
            return self._obs(), reward, violation, False, False, {}
        return self._obs(), reward, False, False, {"violation": violation}


def make_line_world() -> gym.Env:
    from sgpo_diff.wrappers import CostFromInfo

    # c_step: minus the distance to the interval outside it, +0.2 inside, so a look-ahead network can see it coming
    return CostFromInfo(LineEnv(), key="violation", c_step=lambda obs, info, cost: 0.2 if cost else -float(obs[1]))


if "LineWorld-v0" not in gym.registry:
    gym.register(id="LineWorld-v0", entry_point="line_env:make_line_world", max_episode_steps=60)


class FaultyLineEnv(LineEnv):
    """LineWorld whose step ``bad_step`` (counted over the env's life) returns NaN in ``field`` (reward, the
    violation that becomes cost, or c_step), for the tests of non-finite env outputs."""

    def __init__(self, field: str = "reward", bad_step: int = 250):
        super().__init__()
        self.field, self.bad_step, self.steps = field, bad_step, 0

    def step(self, action):
        obs, reward, term, trunc, info = super().step(action)
        self.steps += 1
        if self.steps == self.bad_step:
            if self.field == "reward":
                reward = float("nan")
            else:
                info = dict(info, violation=float("nan")) if self.field == "cost" else dict(info, c_step=float("nan"))
        return obs, reward, term, trunc, info


def make_faulty_line_world(field: str = "reward", bad_step: int = 250) -> gym.Env:
    from sgpo_diff.wrappers import CostFromInfo

    env = CostFromInfo(FaultyLineEnv(field, bad_step), key="violation",
                       c_step=lambda obs, info, cost: info.get("c_step", 0.2 if cost else -float(obs[1])))
    return env


if "FaultyLineWorld-v0" not in gym.registry:
    gym.register(id="FaultyLineWorld-v0", entry_point="line_env:make_faulty_line_world", max_episode_steps=60)


class FirstResetLineEnv(LineEnv):
    """LineWorld whose first reset (over the env's life) starts 1e-3 off the start its seed gives, as an env whose
    first reset differs from its later ones (Safety-Gymnasium's SafetyCarGoal1 in its last bits), for the resume
    tests."""

    def __init__(self):
        super().__init__()
        self.resets = 0

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        self.resets += 1
        if self.resets == 1:
            self.x += 1e-3
            obs = self._obs()
        return obs, info


def make_first_reset_line_world() -> gym.Env:
    from sgpo_diff.wrappers import CostFromInfo

    return CostFromInfo(FirstResetLineEnv(), key="violation",
                        c_step=lambda obs, info, cost: 0.2 if cost else -float(obs[1]))


if "FirstResetLineWorld-v0" not in gym.registry:
    gym.register(id="FirstResetLineWorld-v0", entry_point="line_env:make_first_reset_line_world",
                 max_episode_steps=60)
