# PPO defaults (clipped objective). Keys are TrainConfig fields (sgpo_diff/config.py).
algo: ppo
pi_lr: 0.0003
ppo_epochs: 10
ppo_minibatches: 8
clip_ratio: 0.2
target_kl: 0.02
max_grad_norm: 0.5
env_overrides: {}
