# Safety Layer (Dalal et al. 2018) as in section V-D: SGPO with M = {1} and no guide loss (eta = 0). Only what
# differs from the TrainConfig defaults (sgpo_diff/config.py).
algo: sl
horizons: [1]                  # M = {1}: one-step look-ahead only
eta: 0.0                       # no guide loss
env_overrides: {}
