# CPO (Achiam et al. 2017; the paper's baseline): the TrainConfig defaults (sgpo_diff/config.py) hold its trust
# region and CasADi dual. Only what differs from them, and per-env overrides.
algo: cpo
env_overrides: {}
