# TRPO defaults. Keys are TrainConfig fields (sgpo_diff/config.py).
algo: trpo
delta: 0.01
damping: 0.1
cg_iters: 10
backtrack_coef: 0.8
max_backtracks: 15
env_overrides: {}
