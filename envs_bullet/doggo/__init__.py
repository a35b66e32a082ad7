"""The hierarchical Doggo of DoggoGoal-v0: the A1 body and trot gait generator (quadruped.py), and the residual
low-level waypoint policy, its training episodes and quality measure (lowlevel.py). The policy is trained by
``python -m sgpo_diff.train_doggo_lowlevel``, on the training side: envs_bullet imports nothing of sgpo_diff."""
