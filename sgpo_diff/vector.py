"""A vector env whose envs step on threads: for envs that spend their step waiting on a process of their own.

Each env of a Safety-Gymnasium bridge (``sgpo_diff.safety_gymnasium``) sends its request down a pipe and waits for
its worker's answer, and a waiting thread holds no lock (Python's GIL is released in ``select`` and ``os.read``).
``ThreadVectorEnv`` therefore sends all ``num_envs`` requests at once and the workers compute in parallel, as
gymnasium's ``AsyncVectorEnv`` would, without its one extra Python process per env between this process and the
worker. For envs computed in this process under the GIL (the PyBullet tasks) it gains nothing; use ``sync``.

Each env is stepped (and reset) exactly as ``SyncVectorEnv`` steps it, with the same action and seed, and the
results are put together in env order, so the transitions are ``SyncVectorEnv``'s bit for bit. Autoreset is
disabled (the caller resets finished envs, as ``sgpo_diff.rollout`` does): the only mode this class implements.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from copy import deepcopy

import gymnasium as gym
import numpy as np
from gymnasium.vector.utils import concatenate, iterate

__all__ = ["ThreadVectorEnv"]


class ThreadVectorEnv(gym.vector.SyncVectorEnv):
    """``SyncVectorEnv`` (``autoreset_mode=DISABLED``) whose envs are made, stepped and reset on one thread each."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], copy: bool = True):
        env_fns = list(env_fns)
        if not env_fns:
            raise ValueError("ThreadVectorEnv needs at least one env function")
        self._pool = ThreadPoolExecutor(len(env_fns), thread_name_prefix="ThreadVectorEnv")
        made = [self._pool.submit(fn) for fn in env_fns]  # a bridge's worker starts in a second or two: at once
        envs, error = [], None
        for future in made:
            try:
                envs.append(future.result())
            except BaseException as e:  # noqa: BLE001 (re-raised below, once the envs made are closed)
                error = error or e
        if error is not None:
            for env in envs:
                env.close()
            self._pool.shutdown()
            raise error
        super().__init__([lambda env=env: env for env in envs], copy=copy,
                         autoreset_mode=gym.vector.AutoresetMode.DISABLED)

    def _map(self, fn: Callable, *iterables) -> list:
        """``[fn(*args) for args in zip(*iterables)]`` on the threads, in order; the first env's error is raised
        once every call has ended. A Ctrl-C while they run waits for them too, so no env is still in a step (and
        no bridge mid-request on its pipe) when the caller goes on to close them."""
        futures = []
        try:
            for args in zip(*iterables, strict=True):
                futures.append(self._pool.submit(fn, *args))
            for future in futures:
                future.exception()
        except BaseException:
            for future in futures:
                future.cancel()
            wait(futures)
            raise
        return [future.result() for future in futures]

    def step(self, actions):
        """``SyncVectorEnv.step`` with autoreset disabled, every env's step at once."""
        if np.any(self._autoreset_envs):
            raise RuntimeError(f"envs {np.flatnonzero(self._autoreset_envs).tolist()} ended and were not reset: "
                               "autoreset is disabled, so reset them (reset(options={'reset_mask': mask})) first")
        results = self._map(lambda env, action: env.step(action), self.envs, iterate(self.action_space, actions))
        infos: dict = {}
        for i, (obs, reward, terminated, truncated, info) in enumerate(results):
            self._env_obs[i] = obs
            self._rewards[i], self._terminations[i], self._truncations[i] = reward, terminated, truncated
            infos = self._add_info(infos, info, i)
        self._observations = concatenate(self.single_observation_space, self._env_obs, self._observations)
        self._autoreset_envs = np.logical_or(self._terminations, self._truncations)
        return (deepcopy(self._observations) if self.copy else self._observations, np.copy(self._rewards),
                np.copy(self._terminations), np.copy(self._truncations), infos)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """``SyncVectorEnv.reset`` (``seed`` None, an int for ``seed + i``, or one per env; ``options["reset_mask"]``
        resets those envs only), every env's reset at once."""
        if seed is None:
            seed = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seed = [int(seed) + i for i in range(self.num_envs)]
        if len(seed) != self.num_envs:
            raise ValueError(f"{len(seed)} seeds for {self.num_envs} envs: give one per env, an int or None")
        mask = None if options is None else options.get("reset_mask")
        if options is not None:  # what SyncVectorEnv passes on: the options without the mask (not popped here)
            options = {k: v for k, v in options.items() if k != "reset_mask"}
        if mask is None:
            mask = np.ones(self.num_envs, dtype=np.bool_)
        elif not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (self.num_envs,)
                  and mask.any()):
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},) with at "
                             f"least one True, got {mask!r}")
        chosen = np.flatnonzero(mask).tolist()
        results = self._map(lambda i: self.envs[i].reset(seed=seed[i], options=options), chosen)
        self._terminations[mask] = self._truncations[mask] = self._autoreset_envs[mask] = False
        infos: dict = {}
        for i, (obs, info) in zip(chosen, results, strict=True):
            self._env_obs[i] = obs
            infos = self._add_info(infos, info, i)
        self._observations = concatenate(self.single_observation_space, self._env_obs, self._observations)
        return deepcopy(self._observations) if self.copy else self._observations, infos

    def close_extras(self, **kwargs) -> None:
        super().close_extras(**kwargs)
        self._pool.shutdown()
