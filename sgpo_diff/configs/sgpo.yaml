# SGPO (paper section V). The TrainConfig defaults (sgpo_diff/config.py) are SGPO's: CPO's trust region, the
# safeguard (eq. 6-8), the look-ahead networks (eq. 7, 12) and the guide loss (eq. 10-11). This file holds only what
# differs from them (nothing), and per-env overrides; task constants (the Jackal's d_step) are in tasks.yaml.
algo: sgpo
env_overrides: {}
