# SGPO (paper section V). The TrainConfig defaults (sgpo_diff/config.py) are SGPO's: CPO's trust region, the
# safeguard (eq. 6-8), the look-ahead networks (eq. 7, 12) and the guide loss (eq. 10-11). This file holds only what
# differs from them, and per-env overrides; task constants (the Jackal's d_step) are in tasks.yaml.
algo: sgpo
# The look-ahead horizons M per bundled task, from its robot's stopping time T (python -m
# sgpo_diff.experiments.geometry --stopping): the farthest row about 3 T ahead, never below the paper's 21 steps
# (sgpo_diff.experiments.geometry.derived_horizons; a test checks these lists against it). The paper's M for every
# task: --set horizons=[1,6,11,16,21]. Other envs keep the TrainConfig default, the paper's M.
env_overrides:
  envs_bullet/PointGoal-v0: {horizons: [1, 6, 11, 16, 21, 26, 31, 36, 41]}            # T = 14 steps
  envs_bullet/CarGoal-v0: {horizons: [1, 6, 11, 16, 21, 26, 31, 36, 41, 46, 51, 56, 61]}  # T = 21 steps
  envs_bullet/JackalNav-v0: {horizons: [1, 6, 11, 16, 21, 26, 31]}                    # T = 10 steps
  envs_bullet/JackalNavReal-v0: {horizons: [1, 6, 11, 16, 21, 26, 31]}                # the same robot
  envs_bullet/DoggoGoal-v0: {horizons: [1, 6, 11, 16, 21]}                            # T = 2 steps: the floor
