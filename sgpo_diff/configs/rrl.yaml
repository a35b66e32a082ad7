# Recovery RL (Thananjeyan et al. 2021; the paper's RRL baseline, section V-C): a PPO task policy (the PPO keys),
# Q_risk and pi_rec (the rrl_* keys), with the offline phase of algos/rrl.py; their defaults are in TrainConfig
# (sgpo_diff/config.py). Only what differs from them.
algo: rrl
env_overrides: {}
