# PPO (clipped objective): the TrainConfig defaults (sgpo_diff/config.py) hold its keys (pi_lr, ppo_*, clip_ratio,
# target_kl, max_grad_norm). Only what differs from them.
algo: ppo
env_overrides: {}
