"""``python -m sgpo_diff``: what the package offers on the command line and from Python."""

from sgpo_diff.cli import COMMANDS


def main() -> None:
    from sgpo_diff.version import __version__

    print(f"sgpo-diff {__version__}: Safety Guided Policy Optimization with a differentiable safeguard\n")
    print("command lines (each also as python -m MODULE; --help for its options):")
    for script, module, what in COMMANDS:
        print(f"  {script:14s} python -m {module:20s} {what}")
    print("\nfrom Python:\n  agent = sgpo_diff.load_agent(RUN_DIR); action = agent.act(obs, info)\n"
          "  env = sgpo_diff.SafeguardWrapper(env, agent.safeguard, agent.normalizer)\n"
          "  sgpo_diff.wrappers.CostFromInfo(env, key=...)   # info['cost'] and info['c_step'] for your own env")


if __name__ == "__main__":
    main()
