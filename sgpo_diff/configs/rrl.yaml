# Recovery RL defaults (Thananjeyan et al. 2021; the paper's RRL baseline, section V-C). Keys are TrainConfig fields
# (sgpo_diff/config.py); the task policy is PPO (the PPO keys), Q_risk and pi_rec use the rrl_* keys.
algo: rrl
pi_lr: 0.0003
ppo_epochs: 10
ppo_minibatches: 8
clip_ratio: 0.2
target_kl: 0.02
max_grad_norm: 0.5
cost_limit_per_step: 0.025
rrl_gamma_risk: 0.9
rrl_eps_risk: 0.3
rrl_lr: 0.0003
rrl_updates: 100
rrl_batch: 512
rrl_replay_size: 100000
rrl_tau: 0.02
rrl_rec_noise: 0.1
rrl_offline_steps: 150000        # the offline phase (algos/rrl.py): env steps of the random behaviour policy,
rrl_offline_hold: 20             # each uniform random action held this many steps,
rrl_offline_updates: 3000        # then minibatch steps pretraining Q_risk and pi_rec; not counted in total_steps
env_overrides: {}
