# TRPO: the TrainConfig defaults (sgpo_diff/config.py) hold its trust region. Only what differs from them.
algo: trpo
env_overrides: {}
