"""The Safety-Gym-style goal task (paper section V-A) over any robot, in PyBullet with the Gymnasium 1.x API.

The robot must reach a goal disk while avoiding hazard disks. Per step (dt = 0.02 s):

    reward  r = (d_g[t-1] - d_g[t]) + 1[d_g[t] <= goal_radius]          (eq. 13)
    c_step  = hazard_radius - d_h,   cost = 1[c_step > 0]               (section V-A; d_h to the nearest centre)

When the goal is reached a new goal is drawn and the episode goes on; the task itself never terminates (the
registered IDs add a TimeLimit of 1000 steps). Observation layout: see OBS_LAYOUT / `obs_layout` and docs/envs.md.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p

from envs_bullet.arena import (
    ArenaBodies,
    ArenaConfig,
    nearest_hazard_distance,
    pseudo_lidar,
    sample_goal,
    sample_layout,
)
from envs_bullet.robots import ROBOTS, Robot
from envs_bullet.task_base import PyBulletTask, hazard_costs, to_body


def observation_layout(lidar_bins: int) -> dict[str, slice]:
    """Name -> slice of the observation vector (24 entries with the default 16 LiDAR bins)."""
    return {
        "accelerometer": slice(0, 2),  # body-frame x (forward), y (left), m/s^2
        "velocimeter": slice(2, 4),  # body-frame x, y, m/s
        "gyro": slice(4, 5),  # yaw rate, rad/s
        "goal_direction": slice(5, 7),  # unit vector to the goal centre, body frame
        "goal_distance": slice(7, 8),  # m, robot centre to goal centre, saturated at 4 * extent
        "hazard_lidar": slice(8, 8 + lidar_bins),  # pseudo-LiDAR of hazard centres, in [0, 1]
    }


OBS_LAYOUT = observation_layout(16)


class GoalTask(PyBulletTask):
    """Reach goals, avoid hazards. `robot` is "point", "car" or a Robot subclass.

    Keyword arguments override the layout (defaults of Safety Gym goal level 1). Ground truth for outside checks:
    `hazards` (N, 2), `goal` (2,) and `robot_pose` (x, y, yaw), world frame, updated every step.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        robot: str | type[Robot] = "point",
        num_hazards: int = 8,
        hazard_radius: float = 0.2,
        goal_radius: float = 0.3,
        extent: float = 1.5,
        lidar_bins: int = 16,
        lidar_max_dist: float = 3.0,
        render_mode: str | None = None,
        render_width: int = 256,
        render_height: int = 256,
    ) -> None:
        if isinstance(robot, str):
            if robot not in ROBOTS:
                raise ValueError(f"unknown robot {robot!r}; choose one of {sorted(ROBOTS)} or pass a Robot subclass")
            robot_cls = ROBOTS[robot]
        elif isinstance(robot, type) and issubclass(robot, Robot):
            robot_cls = robot
        else:
            raise ValueError(f"robot must be a name in {sorted(ROBOTS)} or a Robot subclass, got {robot!r}")
        self._init_render(render_mode, render_width, render_height)
        self.config = ArenaConfig(
            num_hazards=num_hazards, hazard_radius=float(hazard_radius), goal_radius=float(goal_radius),
            extent=float(extent), lidar_bins=lidar_bins, lidar_max_dist=float(lidar_max_dist),
        )
        self.dt = robot_cls.control_dt()
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}

        # Spaces. The action box is [-1, 1]^2; step() clips finite actions outside it.
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.obs_layout = observation_layout(self.config.lidar_bins)
        low = np.zeros(8 + self.config.lidar_bins, dtype=np.float32)
        high = np.ones(8 + self.config.lidar_bins, dtype=np.float32)
        for name, bound in (
            ("accelerometer", robot_cls.accel_range),
            ("velocimeter", robot_cls.speed_range),
            ("gyro", robot_cls.yaw_rate_range),
            ("goal_direction", 1.0),
        ):
            low[self.obs_layout[name]], high[self.obs_layout[name]] = -bound, bound
        # The floor has no walls, so the goal-distance sensor saturates at 4 * extent (> the layout diagonal
        # 2 sqrt(2) extent): exact everywhere in the layout square, and a true finite bound.
        high[self.obs_layout["goal_distance"]] = self.goal_dist_range = 4.0 * self.config.extent
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._obs_low, self._obs_high = low.astype(np.float64), high.astype(np.float64)

        # One PyBullet client per env. Build once; reset() restores the saved initial state and moves bodies.
        self._connect(robot_cls.physics_dt)
        if render_mode == "human":
            p.resetDebugVisualizerCamera(
                cameraDistance=2.3 * self.config.extent, cameraYaw=0.0, cameraPitch=-60.0,
                cameraTargetPosition=[0.0, -0.25 * self.config.extent, 0.0], physicsClientId=self.client,
            )
        self.camera = ([0.0, -0.25 * self.config.extent, 0.0], 2.3 * self.config.extent, -60.0, 30.0)
        self.arena = ArenaBodies(self.client, self.config)
        self.robot = robot_cls(self.client)
        self.robot.settle()
        self._initial_state = p.saveState(physicsClientId=self.client)

        self._hazards = np.zeros((self.config.num_hazards, 2))
        self._goal = np.zeros(2)
        self._pose = np.zeros(3)
        self._velocity = np.zeros(2)  # world frame, m/s
        self._accel = np.zeros(2)  # world frame, m/s^2
        self._yaw_rate = 0.0
        self._goal_dist = 0.0
        self._needs_reset = True

    # ------------------------------------------------------------------ ground truth
    @property
    def hazards(self) -> np.ndarray:
        """Hazard centres (N, 2), world frame (a copy)."""
        return self._hazards.copy()

    # ------------------------------------------------------------------ Gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw a new layout from self.np_random (re-seeded by `seed`) and put the robot at rest in it."""
        self._start_reset(seed, options)
        layout = sample_layout(self.np_random, self.config, self.robot.radius)
        p.restoreState(self._initial_state, physicsClientId=self.client)
        self._place(layout.robot_xy, layout.robot_yaw, layout.goal, layout.hazards)
        return self._finish_reset()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance dt = physics_dt * substeps seconds. Finite actions outside [-1, 1]^2 are clipped."""
        a = self._start_step(action)  # raises before anything in the simulation changes
        for _ in range(self.robot.substeps):
            self.robot.apply_action(a)
            p.stepSimulation(physicsClientId=self.client)
        self._read_robot()

        last_goal_dist = self._goal_dist
        self._goal_dist = self._distance_to_goal()
        goal_reached = self._goal_dist <= self.config.goal_radius
        reward = last_goal_dist - self._goal_dist + (1.0 if goal_reached else 0.0)  # eq. 13
        if goal_reached:  # a new goal; the next Δd_g is measured to it
            self._goal = sample_goal(self.np_random, self.config, self._pose[:2], self._hazards, self.robot.radius)
            self.arena.move_goal(self._goal)
            self._goal_dist = self._distance_to_goal()
        if self.render_mode == "human":
            self.render()
        return self._observation(), float(reward), False, False, self._info(goal_reached)

    # ------------------------------------------------------------------ helpers
    def set_layout(
        self,
        robot_xy: Any = None,
        robot_yaw: float | None = None,
        goal: Any = None,
        hazards: Any = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Place the robot (at rest), goal and/or hazards exactly (world frame); None keeps the current value.

        For tests and scripted scenarios, after reset(). The next reward measures Δd_g from this placement.
        Returns the observation and info of the new placement.
        """
        if self._needs_reset:
            raise RuntimeError("call reset() before set_layout()")
        robot_xy = self._pose[:2] if robot_xy is None else self._as_array("robot_xy", robot_xy, (2,))
        robot_yaw = float(self._pose[2]) if robot_yaw is None else float(robot_yaw)
        goal = self._goal if goal is None else self._as_array("goal", goal, (2,))
        shape = (self.config.num_hazards, 2)
        hazards = self._hazards if hazards is None else self._as_array("hazards", hazards, shape)
        self._place(robot_xy, robot_yaw, goal, hazards)
        return self._observation(), self._info(goal_reached=False)

    def clone_state(self) -> dict[str, Any]:
        """The whole simulation state: PyBullet's bodies, the task's own variables and its RNG.

        For look-ahead simulation (e.g. finite differences of future costs): step freely, then
        ``restore_state(state)`` returns to this exact state (later steps are bit-identical). Each clone holds
        a PyBullet state in memory until ``free_state(state)``.
        """
        if self._needs_reset:
            raise RuntimeError("call reset() before clone_state()")
        return {"bullet": p.saveState(physicsClientId=self.client), "goal": self._goal.copy(),
                "pose": self._pose.copy(), "velocity": self._velocity.copy(), "accel": self._accel.copy(),
                "yaw_rate": self._yaw_rate, "goal_dist": self._goal_dist,
                "rng": copy.deepcopy(self.np_random.bit_generator.state)}

    def restore_state(self, state: dict[str, Any]) -> None:
        """Return to a state from :meth:`clone_state` (the clone stays valid)."""
        p.restoreState(state["bullet"], physicsClientId=self.client)
        if not np.array_equal(self._goal, state["goal"]):
            self._goal = state["goal"].copy()
            self.arena.move_goal(self._goal)
        self._pose[:], self._velocity[:], self._accel[:] = state["pose"], state["velocity"], state["accel"]
        self._yaw_rate, self._goal_dist = state["yaw_rate"], state["goal_dist"]
        self.np_random.bit_generator.state = copy.deepcopy(state["rng"])

    def free_state(self, state: dict[str, Any]) -> None:
        """Release a clone's PyBullet state."""
        p.removeState(state["bullet"], physicsClientId=self.client)

    @staticmethod
    def _as_array(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
        arr = np.array(value, dtype=np.float64)
        if arr.shape != shape or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be a finite array of shape {shape}, got {value!r}")
        return arr

    def _place(self, robot_xy: np.ndarray, robot_yaw: float, goal: np.ndarray, hazards: np.ndarray) -> None:
        self._hazards = np.array(hazards, dtype=np.float64).reshape(-1, 2)
        self._goal = np.array(goal, dtype=np.float64)
        self.robot.reset(float(robot_xy[0]), float(robot_xy[1]), float(robot_yaw))
        self.arena.move_hazards(self._hazards)
        self.arena.move_goal(self._goal)
        self._read_robot()
        self._accel[:] = 0.0  # at rest
        self._goal_dist = self._distance_to_goal()

    def _read_robot(self) -> None:
        s = self.robot.state()
        self._pose[:] = (s.x, s.y, s.yaw)
        self._accel[0] = (s.vx - self._velocity[0]) / self.dt
        self._accel[1] = (s.vy - self._velocity[1]) / self.dt
        self._velocity[:] = (s.vx, s.vy)
        self._yaw_rate = s.yaw_rate


    def _observation(self) -> np.ndarray:
        """[accel_xy, vel_xy, gyro_z (saturated at the sensor ranges), goal_dir_xy, goal_dist, hazard LiDAR]."""
        yaw = self._pose[2]
        gx, gy = to_body(yaw, self._goal[0] - self._pose[0], self._goal[1] - self._pose[1])
        d = self._goal_dist
        obs = np.empty(8 + self.config.lidar_bins, dtype=np.float64)
        obs[0:8] = (
            *to_body(yaw, *self._accel),
            *to_body(yaw, *self._velocity),
            self._yaw_rate,
            gx / d if d > 0 else 0.0, gy / d if d > 0 else 0.0,
            d,
        )
        obs[8:] = pseudo_lidar(
            self._pose[:2], yaw, self._hazards, self.config.lidar_bins, self.config.lidar_max_dist
        )
        np.clip(obs, self._obs_low, self._obs_high, out=obs)
        return obs.astype(np.float32)

    def _info(self, goal_reached: bool) -> dict[str, Any]:
        d_h = nearest_hazard_distance(self._pose[:2], self._hazards)
        c_step, cost = hazard_costs(d_h, self.config.hazard_radius)
        return {
            "c_step": c_step,
            "cost": cost,
            "goal_dist": self._goal_dist,
            "hazard_dist": d_h,
            "goal_reached": bool(goal_reached),
        }
