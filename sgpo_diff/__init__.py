"""sgpo-diff: Safety Guided Policy Optimization with a differentiable safeguard.

From your own code: ``sgpo_diff.learn(algo="sgpo", env="PointGoal", total_steps=300_000)`` trains and returns the
run directory (sgpo_diff/train.py); ``sgpo_diff.load_agent(run_dir).act(obs, info)`` acts (sgpo_diff/agent.py);
``sgpo_diff.SafeguardWrapper(env, agent.safeguard, agent.normalizer)`` puts a trained safeguard on an env
(sgpo_diff/wrappers.py). Importing it registers ``sgpo_diff/SafetyPointGoal1-v0`` and the other Safety-Gymnasium
Goal tasks (sgpo_diff/envs.py, the env gateway; no worker starts) and imports neither torch nor the simulators.
"""

from sgpo_diff.version import __version__

__all__ = ["SafeguardWrapper", "TrainedAgent", "__version__", "learn", "load_agent"]

GYMNASIUM_FLOOR = (1, 1)  # gymnasium.vector.AutoresetMode; pyproject.toml says the same


def check_gymnasium(version: str) -> None:
    """ImportError, saying what to install, if ``version`` of gymnasium is older than GYMNASIUM_FLOOR."""
    parts = []
    for p in version.split(".")[:2]:
        digits = "".join(c for c in p if c.isdigit())
        parts.append(int(digits) if digits else 0)
    if tuple(parts) < GYMNASIUM_FLOOR:
        floor = ".".join(map(str, GYMNASIUM_FLOOR))
        raise ImportError(f"sgpo-diff needs gymnasium >= {floor}, found {version}: pip install 'gymnasium>={floor},<2'")


def _installed_gymnasium() -> str:
    from importlib.metadata import version

    return version("gymnasium")


check_gymnasium(_installed_gymnasium())

from sgpo_diff.envs import register_bridge as _register_bridge  # noqa: E402

_register_bridge()  # sgpo_diff/Safety<Robot>Goal1-v0: the Safety-Gymnasium bridge (starts no worker)

_LAZY = {"load_agent": "sgpo_diff.agent", "TrainedAgent": "sgpo_diff.agent", "learn": "sgpo_diff.train",
         "SafeguardWrapper": "sgpo_diff.wrappers"}


def __getattr__(name: str):  # lazy: importing sgpo_diff does not import torch
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'sgpo_diff' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
