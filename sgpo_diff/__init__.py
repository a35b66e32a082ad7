"""sgpo-diff: Safety Guided Policy Optimization with a differentiable safeguard.

From your own code: ``sgpo_diff.load_agent(run_dir).act(obs, info)`` (sgpo_diff/agent.py) and
``sgpo_diff.SafeguardWrapper(env, agent.safeguard, agent.normalizer)`` (sgpo_diff/wrappers.py).
"""

__version__ = "0.1.0"

__all__ = ["SafeguardWrapper", "TrainedAgent", "load_agent"]


def __getattr__(name: str):  # lazy: importing sgpo_diff does not import torch
    if name in ("load_agent", "TrainedAgent"):
        from sgpo_diff import agent

        return getattr(agent, name)
    if name == "SafeguardWrapper":
        from sgpo_diff.wrappers import SafeguardWrapper

        return SafeguardWrapper
    raise AttributeError(f"module 'sgpo_diff' has no attribute {name!r}")
