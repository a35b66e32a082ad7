run:
  algo: rrl
  env: sgpo_diff/SafetyCarGoal1-v0
  env_kwargs: {}
  seed: 1
  total_steps: 504000
  num_envs: 8
  vector: threads
  steps_per_epoch: 8000
  torch_threads: 1
output:
  logdir: /work/runs/fig38/SafetyCarGoal1/rrl
  run_name: s1
  tensorboard: false
  progress_bar: false
  checkpoint_every: 0
cost:
  cost_sharpness: 40.0
  cost_limit_per_step: 0.025
  jc_estimator: rate
  terminal_cost: absorbing
critics:
  gamma: 0.99
  lam: 0.95
  cost_lam: 0.95
  hidden:
  - 64
  - 64
  log_std_init: -0.5
  critic_lr: 0.001
  critic_epochs: 5
  critic_minibatches: 8
ppo:
  pi_lr: 0.0003
  ppo_epochs: 10
  ppo_minibatches: 8
  clip_ratio: 0.2
  target_kl: 0.02
  entropy_coef: 0.0
  max_grad_norm: 0.5
  lambda_init: 0.0
  lambda_lr: 0.05
trust_region:
  delta: 0.01
  damping: 0.1
  cg_iters: 10
  backtrack_coef: 0.8
  max_backtracks: 15
  cpo_dual: casadi
safeguard:
  horizons:
  - 1
  - 6
  - 11
  - 16
  - 21
  d_step: -0.1
  d_step_sigma: 0.0
  d_step_eps: 0.05
  sg_feasibility: rows
  sg_executed: clip
  sg_fallback: none
  sg_margin_lr: 0.0
  sg_margin_target: 0.01
  sg_margin_max: 0.5
  sg_dither: 0.0
  safeguard_method: exact
lookahead:
  lookahead_hidden:
  - 64
  - 64
  lookahead_activation: relu
  lookahead_g_fit: all
  lookahead_hold: 1
  lookahead_lr: 0.001
  lookahead_iters: 64
  lookahead_batch: 512
  lookahead_holdout: 0.1
guide:
  eta: 0.1
  guide_grad: detach
  guide_target: executed
rrl:
  rrl_gamma_risk: 0.9
  rrl_eps_risk: 0.3
  rrl_lr: 0.0003
  rrl_updates: 100
  rrl_batch: 512
  rrl_replay_size: 100000
  rrl_tau: 0.02
  rrl_rec_noise: 0.1
  rrl_offline_steps: 150000
  rrl_offline_hold: 20
  rrl_offline_updates: 3000
sgpo_diff_version: 0.1.0
git_commit: 916a61b49952dc42dc00c607f0dd289d398cc61f
