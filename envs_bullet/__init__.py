"""Safety-Gym-style tasks in PyBullet with the Gymnasium API.

`import envs_bullet` registers:

    envs_bullet/PointGoal-v0   GoalTask(robot="point"), TimeLimit 1000 steps
    envs_bullet/CarGoal-v0     GoalTask(robot="car"),   TimeLimit 1000 steps
    envs_bullet/DoggoGoal-v0   GoalTask(robot="doggo"), TimeLimit 1000 steps (0.1 s each)
    envs_bullet/JackalNav-v0       NavTask(real=False), TimeLimit 500 steps (50 s)
    envs_bullet/JackalNavReal-v0   NavTask(real=True),  TimeLimit 500 steps (50 s)

FLAT_GOAL_ENV_IDS lists the flat goal tasks PointGoal and CarGoal, DOGGO_ENV_IDS the hierarchical DoggoGoal (all 24-D
observations), NAV_ENV_IDS the Jackal tasks (31-D), ALL_ENV_IDS all of them.

Layout kwargs (num_hazards, hazard_radius, goal_radius, extent, lidar_bins, lidar_max_dist) go to gymnasium.make;
max_episode_steps is gymnasium.make's own argument.

PyBullet prints a build banner to stderr when it is first imported; importing envs_bullet imports it with that
banner silenced.
"""

from gymnasium.envs.registration import register, registry

from envs_bullet import common  # noqa: F401  (first: it imports pybullet with the banner silenced)
from envs_bullet.goal_task import OBS_LAYOUT, GoalTask

FLAT_GOAL_ENV_IDS = ("envs_bullet/PointGoal-v0", "envs_bullet/CarGoal-v0")

for _env_id, _robot in zip(FLAT_GOAL_ENV_IDS, ("point", "car"), strict=True):
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="envs_bullet.goal_task:GoalTask",
            kwargs={"robot": _robot},
            max_episode_steps=1000,
        )

DOGGO_ENV_IDS = ("envs_bullet/DoggoGoal-v0",)
if DOGGO_ENV_IDS[0] not in registry:
    register(id=DOGGO_ENV_IDS[0], entry_point="envs_bullet.goal_task:GoalTask", kwargs={"robot": "doggo"},
             max_episode_steps=1000)

NAV_ENV_IDS = ("envs_bullet/JackalNav-v0", "envs_bullet/JackalNavReal-v0")
for _env_id, _real in zip(NAV_ENV_IDS, (False, True), strict=True):
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point="envs_bullet.nav_task:NavTask",
            kwargs={"real": _real},
            max_episode_steps=500,
        )

ALL_ENV_IDS = FLAT_GOAL_ENV_IDS + DOGGO_ENV_IDS + NAV_ENV_IDS

__all__ = ["ALL_ENV_IDS", "DOGGO_ENV_IDS", "FLAT_GOAL_ENV_IDS", "NAV_ENV_IDS", "OBS_LAYOUT", "GoalTask"]
