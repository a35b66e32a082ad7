# CPO defaults (Achiam et al. 2017; the paper's baseline). Keys are TrainConfig fields (sgpo_diff/config.py).
algo: cpo
delta: 0.01            # KL trust region
damping: 0.1
cg_iters: 10
backtrack_coef: 0.8
max_backtracks: 15
cpo_dual: casadi
cost_limit_per_step: 0.025   # d; J_C <= d / (1 - gamma)
env_overrides:
  envs_bullet/CarGoal-v0:
    delta: 0.01
