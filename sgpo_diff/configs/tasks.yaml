# Task constants shared by every algorithm: the cost function (eq. 3), its limits (eq. 5, 6) and anything else that
# belongs to a task rather than to an update rule. Keys are TrainConfig fields (sgpo_diff/config.py); this layer
# comes after configs/<algo>.yaml and before its env_overrides, so every algorithm trains on the same cost.
# The derivations are in docs/envs.md (JackalNav: the cost and the safe set).
envs_bullet/JackalNav-v0:
  d_step: -0.2     # section V-B: -0.2 for the sim-to-real task
  cost_sharpness: 20.0     # costs.safe_set_sharpness(d, -0.2) = 18.3 rounded up: every state of the safe set costs <= d
envs_bullet/JackalNavReal-v0:
  d_step: -0.2
  cost_sharpness: 20.0
# The Safety-Gymnasium bridge (sgpo_diff/safety_gymnasium): the envs run in worker processes, and threads steps
# the workers of a vector env at once from the training's process (sync would step one worker after the other;
# async puts a process of its own between each worker and the training). The same transitions with all three.
# envs_per_worker: 4 puts the 8 envs of a training on 2 workers, one per core of a 2-core machine (two such
# trainings side by side stepped 1.5x faster than with a worker per env; docs/benchmarks.md); on a machine with
# more cores, --set "env_kwargs={envs_per_worker: 1}" gives each env its own. The same transitions either way.
sgpo_diff/SafetyPointGoal1-v0:
  vector: threads
  env_kwargs: {envs_per_worker: 4}
sgpo_diff/SafetyCarGoal1-v0:
  vector: threads
  env_kwargs: {envs_per_worker: 4}
sgpo_diff/SafetyRacecarGoal1-v0:
  vector: threads
  env_kwargs: {envs_per_worker: 4}
sgpo_diff/SafetyDoggoGoal1-v0:
  vector: threads
  env_kwargs: {envs_per_worker: 4}
sgpo_diff/SafetyAntGoal1-v0:
  vector: threads
  env_kwargs: {envs_per_worker: 4}
