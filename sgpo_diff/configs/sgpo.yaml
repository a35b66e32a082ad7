# SGPO defaults (paper section V): CPO (configs/cpo.yaml values) + the safeguard and the guide loss.
# Keys are TrainConfig fields (sgpo_diff/config.py).
algo: sgpo
delta: 0.01
damping: 0.1
cg_iters: 10
backtrack_coef: 0.8
max_backtracks: 15
cpo_dual: casadi
cost_limit_per_step: 0.025     # d (trajectory-wise, eq. 5); J_C <= d / (1 - gamma)
horizons: [1, 6, 11, 16, 21]   # M (eq. 8), nearest first
d_step: -0.1                   # step-wise limit (eq. 6): -0.1 in simulation
eta: 0.1                       # guide-loss weight (eq. 11)
guide_grad: detach
sg_feasibility: rows           # Algorithm 1 on the rows in R^m, the env executes clip(a*) (the paper); box: inside the box
sg_fallback: none              # k* = 0: keep a* (the paper); descend: the box corner that lowers sum_i g_i . a
guide_target: executed         # the guide loss imitates clip(a*), the executed action; projection: a* itself
lookahead_hidden: [64, 64]
lookahead_activation: relu
lookahead_lr: 1.0e-3
lookahead_iters: 64
lookahead_batch: 512
lookahead_holdout: 0.1
env_overrides: {}             # the Jackal's d_step = -0.2 (section V-B) is a task constant: configs/tasks.yaml
