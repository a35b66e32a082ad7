# PPO-Lagrangian: PPO's keys and lambda_init, lambda_lr (per epoch, on J_C - D in units of the discounted cost) have
# their defaults in TrainConfig (sgpo_diff/config.py). Only what differs from them.
algo: ppo-lag
env_overrides: {}
