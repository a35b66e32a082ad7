"""sgpo-diff: Safety Guided Policy Optimization with a differentiable safeguard.

From your own code: ``sgpo_diff.load_agent(run_dir).act(obs, info)`` (sgpo_diff/agent.py) and
``sgpo_diff.SafeguardWrapper(env, agent.safeguard, agent.normalizer)`` (sgpo_diff/wrappers.py). Importing it
registers ``sgpo_diff/SafetyPointGoal1-v0`` and the other Safety-Gymnasium Goal tasks (sgpo_diff/safety_gymnasium/).
"""

__version__ = "0.1.0"

__all__ = ["SafeguardWrapper", "TrainedAgent", "load_agent"]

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

from sgpo_diff.safety_gymnasium import register_envs as _register_envs  # noqa: E402

_register_envs()  # sgpo_diff/Safety<Robot>Goal1-v0: the Safety-Gymnasium bridge (starts no worker)


def __getattr__(name: str):  # lazy: importing sgpo_diff does not import torch
    if name in ("load_agent", "TrainedAgent"):
        from sgpo_diff import agent

        return getattr(agent, name)
    if name == "SafeguardWrapper":
        from sgpo_diff.wrappers import SafeguardWrapper

        return SafeguardWrapper
    raise AttributeError(f"module 'sgpo_diff' has no attribute {name!r}")
