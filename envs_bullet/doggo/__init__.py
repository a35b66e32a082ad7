"""The hierarchical Doggo of DoggoGoal-v0: the A1 body and trot gait generator (quadruped.py), the residual
low-level waypoint policy and its quality measure (lowlevel.py), and its TRPO training (train_lowlevel.py)."""
