# PPO-Lagrangian defaults. Keys are TrainConfig fields (sgpo_diff/config.py).
algo: ppo-lag
pi_lr: 0.0003
ppo_epochs: 10
ppo_minibatches: 8
clip_ratio: 0.2
target_kl: 0.02
max_grad_norm: 0.5
lambda_init: 0.0
lambda_lr: 0.05        # per epoch, on J_C - D (units of the discounted cost)
env_overrides: {}
