"""The env gateway: the one place envs are registered, their IDs resolved and single and vector envs made.

Registered IDs: ``envs_bullet/<Task>-v0`` (the PyBullet tasks, registered by importing envs_bullet, which happens
here and nowhere else) and ``sgpo_diff/Safety<Robot>Goal1-v0`` (the Safety-Gymnasium bridge, registered by
``import sgpo_diff``; it starts no worker). An ID is given as a registered ID, a short name of this project's envs
(``PointGoal``, ``SafetyPointGoal1``: :func:`expand_env_id`) or ``module:EnvId`` (your own module registers it;
from a run's config.yaml it is never imported from inside the run directory: :func:`env_spec`).

Every other module makes its envs with :func:`make` and :func:`make_vector`, and reads an env's time limit with
:func:`time_limit`.
"""

from __future__ import annotations

import difflib
import multiprocessing
import signal
from collections.abc import Callable
from pathlib import Path

from sgpo_diff.errors import ConfigError

__all__ = ["check_env_id", "env_spec", "episode_length", "expand_env_id", "make", "make_vector", "register",
           "refuse_module_inside", "register_bridge", "time_limit"]


def register_bridge() -> None:
    """Register the Safety-Gymnasium bridge's IDs (idempotent; no worker starts, no simulator is imported):
    ``import sgpo_diff`` does this."""
    from sgpo_diff.safety_gymnasium import register_envs

    register_envs()


def register() -> None:
    """Register every bundled env ID with gymnasium (idempotent): envs_bullet's by importing it (PyBullet) and
    the Safety-Gymnasium bridge's."""
    import envs_bullet  # noqa: F401  (registers the envs_bullet IDs on import)

    register_bridge()


def make(env_id: str, **kwargs):
    """``gymnasium.make(env_id, **kwargs)`` once every bundled ID is registered (``env_id`` as registered: resolve
    a short name or ``module:EnvId`` with :func:`env_spec` first where it comes from a user)."""
    import gymnasium as gym

    register()
    return gym.make(env_id, **kwargs)


def _thunk(env_id: str, env_kwargs: dict, wrapper: Callable | None) -> Callable:
    def thunk():
        if multiprocessing.parent_process() is not None:  # an AsyncVectorEnv worker: Ctrl-C is the parent's job
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        env = make(env_id, **env_kwargs)
        return env if wrapper is None else wrapper(env)

    return thunk


VECTOR_KINDS = ("sync", "async", "threads")


def make_vector(env_id: str, num_envs: int, vector: str = "sync", env_kwargs: dict | None = None,
                wrapper: Callable | None = None):
    """``num_envs`` copies of ``env_id`` in a vector env, each wrapped by ``wrapper`` (e.g. the rollout's episode
    recorder), autoreset disabled (the caller resets). ``vector``: ``sync`` (one env after the other),
    ``async`` (one process per env) or ``threads`` (:class:`ThreadVectorEnv`: one thread per env, for envs that
    wait on a process of their own, as the Safety-Gymnasium bridge's do). All three give the same transitions."""
    import gymnasium as gym

    fns = [_thunk(env_id, dict(env_kwargs or {}), wrapper) for _ in range(num_envs)]
    mode = gym.vector.AutoresetMode.DISABLED
    if vector == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)
    if vector == "async":
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=mode)
    if vector == "threads":
        from sgpo_diff.vector import ThreadVectorEnv

        return ThreadVectorEnv(fns)
    raise ValueError(f"unknown vector env kind {vector!r}; choose one of {', '.join(VECTOR_KINDS)}")


def expand_env_id(env_id: str) -> str:
    """A short name of this project's envs (``PointGoal`` or ``PointGoal-v0``; ``SafetyPointGoal1`` for the
    Safety-Gymnasium bridge) -> ``envs_bullet/PointGoal-v0`` (``sgpo_diff/SafetyPointGoal1-v0``); anything else (a
    registered ID, ``module:EnvId``) passes through."""
    if "/" in env_id or ":" in env_id:
        return env_id
    import gymnasium as gym

    register()

    if env_id in gym.registry:
        return env_id
    name = env_id if env_id.endswith(("-v0", "-v1")) else env_id + "-v0"
    return next((f"{ns}/{name}" for ns in ("envs_bullet", "sgpo_diff") if f"{ns}/{name}" in gym.registry), env_id)


def _module_locations(module: str) -> list[Path]:
    """Where ``module`` (and each package above it) would be imported from, found without running any of it:
    the top level by the import system's finders, each submodule by a file finder in its parent's directories."""
    import importlib.util
    import sys
    from importlib import machinery

    loaders = ((machinery.ExtensionFileLoader, machinery.EXTENSION_SUFFIXES),
               (machinery.SourceFileLoader, machinery.SOURCE_SUFFIXES),
               (machinery.SourcelessFileLoader, machinery.BYTECODE_SUFFIXES))
    parts, out, search = module.split("."), [], []
    for i in range(len(parts)):
        name = ".".join(parts[: i + 1])
        found = sys.modules.get(name)
        if found is not None:
            spec = found.__spec__
        elif i == 0:
            try:
                spec = importlib.util.find_spec(name)
            except (ImportError, ValueError):
                spec = None
        else:
            spec, portions = None, []
            for loc in search:
                s = machinery.FileFinder(str(loc), *loaders).find_spec(name)
                if s is not None and s.loader is not None:
                    spec = s
                    break
                if s is not None:  # a namespace portion
                    portions += list(s.submodule_search_locations or [])
            if spec is None and portions:
                spec = machinery.ModuleSpec(name, None, is_package=True)
                spec.submodule_search_locations = portions
        if spec is None:
            break
        if spec.origin and spec.has_location:
            out.append(Path(spec.origin))
        search = list(spec.submodule_search_locations or [])
        out += [Path(p) for p in search]
        if not search:
            break
    return out


def refuse_module_inside(env_id: str, run_dir: str | Path) -> list[Path]:
    """ConfigError if ``module:EnvId`` (read from ``run_dir``'s config.yaml) would import its module from inside
    the run directory; else where it would be imported from (nothing is imported, nothing of it runs)."""
    if ":" not in env_id:
        return []
    module = env_id.partition(":")[0]
    root, places = Path(run_dir).resolve(), _module_locations(module)
    inside = [p for p in places if p.resolve() == root or root in p.resolve().parents]
    if inside:
        raise ConfigError(f"{Path(run_dir) / 'config.yaml'} names env module {module!r}, which would be "
                          f"imported from inside the run directory ({inside[0]}); a run directory is data, "
                          f"never code: put the module outside it")
    return places


def env_spec(env_id: str, run_dir: str | Path | None = None):
    """The registered ``gymnasium.EnvSpec`` of ``env_id``: the one place an env ID given on a command line or read
    from a run is resolved. ``module:EnvId`` imports ``module`` first (as ``gymnasium.make`` does), so an env
    registered by your own module works; the envs_bullet IDs are always registered. ConfigError otherwise.

    ``run_dir``: the ID comes from that run's config.yaml, which may come from someone else. Its module is then
    imported only from outside the run directory (never a file that came with the run), and the line on stderr
    says which module is imported from where."""
    import importlib
    import sys

    import gymnasium as gym

    register()
    if ":" in env_id:
        module, _, name = env_id.partition(":")
        if run_dir is not None and module not in sys.modules:
            places = refuse_module_inside(env_id, run_dir)
            if places:  # (one that is not found fails below, with its own error)
                print(f"importing module {module!r} from {places[-1]}, named by {Path(run_dir) / 'config.yaml'}",
                      file=sys.stderr)
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise ConfigError(f"env {env_id}: cannot import module {module!r} ({e}); run from the directory that "
                              f"holds it, or put it on PYTHONPATH") from None
        if name not in gym.registry:
            raise ConfigError(f"env {env_id}: importing {module!r} registered no env {name!r}; register it with "
                              f"gymnasium.register(id={name!r}, entry_point=...) in that module")
        return gym.spec(name)
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"unknown env ID {env_id!r}.{hint} Registered envs_bullet IDs: "
                          f"{', '.join(k for k in gym.registry if k.startswith('envs_bullet/'))}")
    return gym.spec(env_id)


def check_env_id(env_id: str, run_dir: str | Path | None = None) -> None:
    """ConfigError unless ``env_id`` resolves (``env_spec``)."""
    env_spec(env_id, run_dir)


def time_limit(env: str, env_kwargs: dict, run_dir: str | Path | None = None) -> int | None:
    """The episode length T of ``env`` (its TimeLimit, or ``max_episode_steps`` of ``env_kwargs``), None for an
    env without a time limit; ConfigError when the env cannot be resolved. ``run_dir`` as for ``env_spec``."""
    spec = env_spec(env, run_dir)  # the env is resolved (and checked) either way
    if env_kwargs.get("max_episode_steps") is not None:
        return int(env_kwargs["max_episode_steps"])
    return None if spec.max_episode_steps is None else int(spec.max_episode_steps)


def episode_length(env: str, env_kwargs: dict, run_dir: str | Path | None = None) -> int:
    """:func:`time_limit`, where one is needed: the CV limit per episode is d T. ConfigError for an env without a
    time limit."""
    steps = time_limit(env, env_kwargs, run_dir)
    if steps is None:
        raise ConfigError(f"env {env} has no time limit (max_episode_steps), so no CV limit per episode")
    return steps
