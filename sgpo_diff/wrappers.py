"""Gymnasium wrappers: the safeguard on any env, and the safety signal this project trains on from any env.

``SafeguardWrapper(env, safeguard, normalizer=None)`` corrects every action with a trained safeguard (eq. 8,
Algorithm 1), reading ``c_step`` from the previous step's (or reset's) info, and reports in ``info``:
``sg_proposed`` (the action given), ``sg_projection`` (a*), ``sg_action`` (what the env ran: clip(a*)),
``sg_kept_rows`` (k*) and ``sg_corrected``. The safeguard comes from ``sgpo_diff.load_agent(run).safeguard`` (with
the run's observation normaliser: ``load_agent(run).normalizer``) or is built from look-ahead networks.

``CostFromInfo(env, key="cost", c_step=None)`` gives an env the two info entries training needs: ``info["cost"]``
(the step's constraint violation, counted as CVs) and ``info["c_step"]`` (the step-wise cost of eq. 6 that the
look-ahead networks predict; <= 0 is safe). ``key`` names the env's own cost entry; a ``step`` that returns six
values (the Safety-Gymnasium style: obs, reward, cost, terminated, truncated, info) is read too, its cost taken. ``c_step(obs, info, cost) -> float`` maps
them to c_step; by default c_step = cost - 0.5 (so a violation is +0.5, a safe step -0.5).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch


class SafeguardWrapper(gym.Wrapper):
    """Execute the safeguard's correction of each action (the env's info needs ``c_step``; see the module)."""

    def __init__(self, env: gym.Env, safeguard, normalizer=None):
        super().__init__(env)
        if not hasattr(safeguard, "rows") or not callable(safeguard):
            raise TypeError(f"safeguard must be a LookaheadSafeguard (e.g. load_agent(run).safeguard), got "
                            f"{type(safeguard).__name__}")
        obs_dim = getattr(getattr(normalizer, "mean", None), "numel", lambda: None)()
        who = "the safeguard's normaliser"
        if obs_dim is None:  # no normaliser: the look-ahead networks' own input size
            obs_dim, who = getattr(getattr(safeguard, "model", None), "obs_dim", None), "the safeguard"
        space = env.observation_space
        if obs_dim is not None and getattr(space, "shape", None) != (obs_dim,):
            raise ValueError(f"{who} takes observations ({obs_dim},), the env gives "
                             f"{getattr(space, 'shape', None)}: use the agent of a run trained on this env")
        low = getattr(safeguard, "low", None)
        if low is not None and getattr(env.action_space, "shape", None) != np.shape(low):
            raise ValueError(f"the safeguard corrects actions {np.shape(low)}, the env takes {env.action_space.shape}: "
                             f"use the agent of a run trained on this env")
        self.safeguard, self.normalizer = safeguard, normalizer
        self._obs: np.ndarray | None = None
        self._c_step: float | None = None

    def _record(self, obs: np.ndarray, info: dict) -> None:
        if "c_step" not in info:
            raise KeyError("SafeguardWrapper needs info['c_step'] from the env's reset and step; wrap the env in "
                           "sgpo_diff.wrappers.CostFromInfo first")
        self._obs, self._c_step = np.asarray(obs, np.float64), float(info["c_step"])

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._record(obs, info)
        return obs, info

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, np.float64).reshape(1, -1)
        o = (self.normalizer.normalize(self._obs[None]) if self.normalizer is not None else
             torch.as_tensor(self._obs[None], dtype=torch.float32))
        record = self.safeguard(o, a, np.array([self._c_step]))
        executed = record.executed[0]
        obs, reward, terminated, truncated, info = self.env.step(executed.astype(self.action_space.dtype))
        info = dict(info, sg_proposed=a[0], sg_projection=record.a_star[0], sg_action=executed,
                    sg_kept_rows=int(record.kept[0]), sg_corrected=bool(np.any(executed != np.clip(a[0], self.safeguard.low,
                                                                                              self.safeguard.high))))
        self._record(obs, info)
        return obs, reward, terminated, truncated, info


class CostFromInfo(gym.Wrapper):
    """Provide ``info["cost"]`` and ``info["c_step"]`` (see the module docstring)."""

    def __init__(self, env: gym.Env, key: str = "cost",
                 c_step: Callable[[Any, dict, float], float] | None = None):
        super().__init__(env)
        self.key = key
        self.c_step_fn = c_step or (lambda obs, info, cost: cost - 0.5)

    def _fill(self, obs, info: dict, cost: float) -> dict:
        info = dict(info)
        info["cost"] = float(cost)
        info["c_step"] = float(self.c_step_fn(obs, info, float(cost)))
        return info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._fill(obs, info, float(info.get(self.key, 0.0)))

    def step(self, action):
        out = self.env.step(action)
        if len(out) == 6:  # Safety-Gymnasium: obs, reward, cost, terminated, truncated, info
            obs, reward, cost, terminated, truncated, info = out
        elif len(out) == 5:
            obs, reward, terminated, truncated, info = out
            if self.key not in info:
                raise KeyError(f"CostFromInfo: the env's step info has no {self.key!r}; pass key= the name of its "
                               f"cost entry (it has {sorted(info)})")
            cost = info[self.key]
        else:
            raise ValueError(f"CostFromInfo: step returned {len(out)} values; expected 5 (Gymnasium) or 6 "
                             "(Safety-Gymnasium: obs, reward, cost, terminated, truncated, info)")
        return obs, reward, terminated, truncated, self._fill(obs, info, float(cost))
