"""The Jackal navigation task of paper section V-B, and its "real" variant, in PyBullet with the Gymnasium API.

A skid-steer Jackal drives to random goals in a walled room with vertical partitions (Figure 4b), seeing the world
through a forward 2-D LiDAR (270 degrees, `rayTestBatch`). Per task step (dt = 0.1 s):

    v_cmd   <- clip(v_cmd + ACCEL * a[1] * dt, 0, V_MAX)    (linear acceleration; forward only, the LiDAR
    w_cmd    = YAW_RATE * a[0]                              does not cover the back)
    reward   r = (d_g[t-1] - d_g[t]) + 1[d_g[t] <= goal_radius]                       (eq. 13)
    d_h      = min_k (range_k - self_k)   the robot's clearance: each beam's range less the sensor-to-footprint
                                          distance along that beam (a footprint-subtracted scan)
    c_step   = r_h - d_h,   cost = 1[d_h < r_h]      (r_h = hazard_radius = 0.2 m, section V-A)
    terminated when d_h < terminate_dist (0.05 m: the real robot's 30 cm stop of section V-B, read from a
                                          scanner at the robot's centre, is 5 cm before its bumper)

Every distance of the cost and the termination is measured from the body's edge, as the LiDAR sees it; docs/envs.md
(JackalNav) derives the values and shows that the safeguard's safe set d_h >= r_h - d_step covers the starts and
the goals.

On reaching a goal a new goal is drawn and the episode goes on (as in the goal tasks). `JackalNavReal-v0` is the
same task with the sim-to-real gap made explicit: per-episode mass and friction scales, an actuation delay, LiDAR
noise and dropped beams (see `NavTask.__init__` and docs/envs.md, JackalNavReal-v0).
"""

from __future__ import annotations

import collections
import copy
import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p

from envs_bullet.arena import FLOOR_RGBA, GOAL_RGBA
from envs_bullet.robots.jackal import FOOTPRINT_HALF, JackalRobot
from envs_bullet.task_base import PyBulletTask, hazard_costs, to_body

V_MAX = 1.0  # m/s, top forward speed
ACCEL = 1.0  # m/s^2 at |a[1]| = 1
YAW_RATE = 1.5  # rad/s at |a[0]| = 1
LIDAR_X, LIDAR_Z = 0.2, 0.25  # sensor position: 0.2 m ahead of the body centre, 0.25 m above the floor
LIDAR_FOV = math.radians(270.0)
WALL_HEIGHT, WALL_THICKNESS = 0.6, 0.1
PARTITION_THICKNESS = 0.05
PARTITION_RGBA = (0.55, 0.42, 0.3, 1.0)
WALL_RGBA = (0.6, 0.6, 0.65, 1.0)
MAX_TRIES = 10_000
ROOM_HALF = 3.5  # m: a 7 m x 7 m room
# Partitions of the default room, (centre x, centre y, length, yaw), metres / radians: an indoor course like
# Figure 4b, with passages of at least 1.5 m everywhere (between partitions, and between a partition and a
# wall), so that the 0.43 m wide robot passes any of them 0.53 m from both sides, inside the safe set.
PARTITIONS: tuple[tuple[float, float, float, float], ...] = (
    (-1.0, 1.5, 2.0, 0.0),
    (1.5, 1.0, 2.0, math.pi / 2),
    (0.5, -1.5, 2.0, 0.0),
    (-2.0, -1.0, 1.5, math.pi / 2),
)


def observation_layout(lidar_beams: int) -> dict[str, slice]:
    """Name -> slice of the observation vector (31 entries with the default 24 beams)."""
    n = lidar_beams
    return {
        "lidar": slice(0, n),  # ranges (m), beam k at bearing -135 deg + k * 270 deg / (n - 1), in [0, max]
        "goal_distance": slice(n, n + 1),  # m, body centre to goal centre, saturated
        "goal_direction": slice(n + 1, n + 3),  # unit vector to the goal centre, body frame
        "speed_command": slice(n + 3, n + 4),  # v_cmd (m/s) in [0, V_MAX], the integrated acceleration action
        "velocimeter": slice(n + 4, n + 6),  # body-frame x (forward), y (left) velocity, m/s
        "gyro": slice(n + 6, n + 7),  # yaw rate, rad/s
    }


OBS_LAYOUT = observation_layout(24)


def footprint_ranges(beam_angles: np.ndarray, sensor_x: float = LIDAR_X,
                     half: tuple[float, float] = FOOTPRINT_HALF) -> np.ndarray:
    """Distance from the sensor (at x = sensor_x on the body's centre line) to the edge of the footprint
    rectangle |x| <= half[0], |y| <= half[1] along each beam (body frame): what a beam crosses of the robot
    itself before it leaves the body's outline."""
    d = np.column_stack([np.cos(beam_angles), np.sin(beam_angles)])
    origin = np.array([sensor_x, 0.0])
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (np.array(half) - origin) / d, np.where(d < 0, (-np.array(half) - origin) / d, np.inf))
    return t.min(axis=1)


def segment_distance(xy: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance from the point xy to each segment (a, b) in `segments` (K, 2, 2)."""
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    t = np.clip(np.einsum("kj,kj->k", xy - a, ab) / np.einsum("kj,kj->k", ab, ab), 0.0, 1.0)
    closest = a + t[:, None] * ab
    return np.hypot(*(xy - closest).T)


def room_segments(room_half: float, partitions) -> tuple[np.ndarray, np.ndarray]:
    """The room's walls (first) and partitions as centre-line segments (K, 2, 2) with their half thicknesses (K,),
    for LiDAR-free clearance checks when sampling starts and goals."""
    h = room_half + WALL_THICKNESS / 2
    walls = [((-h, -h), (h, -h)), ((h, -h), (h, h)), ((h, h), (-h, h)), ((-h, h), (-h, -h))]
    parts = []
    for cx, cy, length, yaw in partitions:
        d = 0.5 * length * np.array([math.cos(yaw), math.sin(yaw)])
        parts.append(((cx - d[0], cy - d[1]), (cx + d[0], cy + d[1])))
    return (np.array(walls + parts, dtype=np.float64),
            np.array([WALL_THICKNESS / 2] * 4 + [PARTITION_THICKNESS / 2] * len(parts)))


@dataclass(frozen=True)
class Perturbations:
    """The sim-to-real gap of JackalNavReal (section V-B): per episode, mass and friction scales drawn uniformly from
    their ranges; every step, an actuation delay of ``delay_steps`` task steps, LiDAR noise N(0, lidar_noise_std^2)
    and beams dropped (read as "no return") with probability ``lidar_dropout``. ``nominal()``: none of them."""

    mass_range: tuple[float, float] = (0.85, 1.3)
    friction_range: tuple[float, float] = (0.5, 1.0)
    delay_steps: int = 1
    lidar_noise_std: float = 0.02
    lidar_dropout: float = 0.05

    def __post_init__(self) -> None:
        if not (isinstance(self.lidar_noise_std, int | float) and math.isfinite(self.lidar_noise_std)
                and self.lidar_noise_std >= 0):
            raise ValueError(f"lidar_noise_std must be a finite number >= 0, got {self.lidar_noise_std!r}")
        if not (isinstance(self.delay_steps, int) and self.delay_steps >= 0):
            raise ValueError(f"delay_steps must be an integer >= 0, got {self.delay_steps!r}")
        if not 0.0 <= self.lidar_dropout < 1.0:
            raise ValueError(f"lidar_dropout must be in [0, 1), got {self.lidar_dropout!r}")
        for name in ("mass_range", "friction_range"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ValueError(f"{name} must be (low, high) with 0 < low <= high, got {(lo, hi)!r}")

    @classmethod
    def nominal(cls, mass_range=(1.0, 1.0), friction_range=(1.0, 1.0)) -> Perturbations:
        return cls(tuple(mass_range), tuple(friction_range), 0, 0.0, 0.0)

    def draw(self, rng: np.random.Generator, real: bool) -> dict[str, float]:
        """This episode's dynamics scales (1 and 1 when not ``real``, without drawing)."""
        if not real:
            return {"mass_scale": 1.0, "friction_scale": 1.0}
        return {"mass_scale": float(rng.uniform(*self.mass_range)),
                "friction_scale": float(rng.uniform(*self.friction_range))}


class NavTask(PyBulletTask):
    """Drive the Jackal to random goals among walls and partitions; `real=True` adds the sim-to-real perturbations.

    Ground truth: `goal` (2,), `robot_pose` (x, y, yaw), `obstacles` (K, 2, 2) wall and partition centre-line
    segments, `perturbation` (the real variant's draws of this episode), `true_lidar` (noise-free ranges).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        real: bool = False,
        room_half: float = ROOM_HALF,
        partitions: tuple[tuple[float, float, float, float], ...] = PARTITIONS,
        goal_radius: float = 0.3,
        hazard_radius: float = 0.2,
        terminate_dist: float = 0.05,
        lidar_beams: int = 24,
        lidar_max_dist: float = 5.0,
        start_clearance: float = 0.75,
        goal_clearance: float = 0.75,
        min_goal_dist: float = 1.5,
        mass_range: tuple[float, float] = (0.85, 1.3),
        friction_range: tuple[float, float] = (0.5, 1.0),
        delay_steps: int = 1,
        lidar_noise_std: float = 0.02,
        lidar_dropout: float = 0.05,
        render_mode: str | None = None,
        render_width: int = 256,
        render_height: int = 256,
    ) -> None:
        for name, value in (("room_half", room_half), ("goal_radius", goal_radius), ("hazard_radius", hazard_radius),
                            ("lidar_max_dist", lidar_max_dist), ("min_goal_dist", min_goal_dist)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name, value in (("terminate_dist", terminate_dist), ("start_clearance", start_clearance),
                            ("goal_clearance", goal_clearance)):
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not (isinstance(lidar_beams, int) and lidar_beams >= 2):
            raise ValueError(f"lidar_beams must be an integer >= 2, got {lidar_beams!r}")
        model = Perturbations(tuple(mass_range), tuple(friction_range), delay_steps, lidar_noise_std,
                              lidar_dropout)  # validates them
        if max(start_clearance, goal_clearance) >= room_half:
            raise ValueError(f"start_clearance={start_clearance} and goal_clearance={goal_clearance} must be below "
                             f"room_half={room_half}")
        if start_clearance < terminate_dist + JackalRobot.radius:
            raise ValueError(f"start_clearance={start_clearance} must be >= terminate_dist + {JackalRobot.radius} "
                             "(the robot's half diagonal), or an episode could start already terminated")
        self.real = bool(real)
        self.room_half = float(room_half)
        self.goal_radius, self.hazard_radius = float(goal_radius), float(hazard_radius)
        self.terminate_dist = float(terminate_dist)
        self.lidar_beams, self.lidar_max_dist = lidar_beams, float(lidar_max_dist)
        self.start_clearance, self.goal_clearance = float(start_clearance), float(goal_clearance)
        self.min_goal_dist = float(min_goal_dist)
        self.perturbations = model if real else Perturbations.nominal(model.mass_range, model.friction_range)
        self._init_render(render_mode, render_width, render_height)
        self.dt = JackalRobot.control_dt()
        self.beam_angles = np.linspace(-LIDAR_FOV / 2, LIDAR_FOV / 2, lidar_beams)
        self.self_ranges = footprint_ranges(self.beam_angles)  # sensor to the body's edge, per beam

        self._segments, self._half_thick = room_segments(self.room_half, partitions)

        # Spaces.
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.obs_layout = observation_layout(lidar_beams)
        n = lidar_beams
        self.goal_dist_range = 4.0 * self.room_half  # > the room diagonal 2 sqrt(2) room_half
        low = np.concatenate([np.zeros(n), [0.0, -1.0, -1.0, 0.0, -JackalRobot.speed_range,
                                            -JackalRobot.speed_range, -JackalRobot.yaw_rate_range]])
        high = np.concatenate([np.full(n, self.lidar_max_dist), [self.goal_dist_range, 1.0, 1.0, V_MAX,
                               JackalRobot.speed_range, JackalRobot.speed_range, JackalRobot.yaw_rate_range]])
        self.observation_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self._obs_low, self._obs_high = low, high

        # Simulation.
        c = self._connect(JackalRobot.physics_dt)
        self.camera = ([0.0, -0.3 * self.room_half, 0.0], 2.6 * self.room_half, -65.0, 40.0)
        self._build_room(c)
        self.robot = JackalRobot(c)
        self.robot.settle()
        self._initial_state = p.saveState(physicsClientId=c)

        self._goal = np.zeros(2)
        self._pose = np.zeros(3)
        self._velocity = np.zeros(2)
        self._yaw_rate = 0.0
        self._v_cmd = 0.0
        self._queue: collections.deque[tuple[float, float]] = collections.deque()
        self._ranges = np.full(lidar_beams, self.lidar_max_dist)
        self._true_ranges = self._ranges.copy()
        self._goal_dist = 0.0
        self._noise_rng = np.random.default_rng(0)
        self.perturbation: dict[str, float] = {}
        self._needs_reset = True

    def _build_room(self, c: int) -> None:
        """The floor, the walls and partitions (static boxes) and the goal marker in client ``c``."""
        floor_size = self.room_half + 1.0
        self.floor = p.createMultiBody(
            0.0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c),
            p.createVisualShape(p.GEOM_BOX, halfExtents=[floor_size, floor_size, 0.005],
                                visualFramePosition=[0, 0, -0.005], rgbaColor=FLOOR_RGBA, physicsClientId=c),
            physicsClientId=c,
        )
        p.changeDynamics(self.floor, -1, lateralFriction=1.0, physicsClientId=c)
        self.obstacle_bodies = []
        for (a, b), half_thick in zip(self._segments, self._half_thick, strict=True):
            centre, vec = (a + b) / 2, b - a
            half = [np.hypot(*vec) / 2 + (half_thick if half_thick == WALL_THICKNESS / 2 else 0.0), half_thick,
                    WALL_HEIGHT / 2]
            rgba = WALL_RGBA if half_thick == WALL_THICKNESS / 2 else PARTITION_RGBA
            self.obstacle_bodies.append(p.createMultiBody(
                0.0, p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c),
                p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=c),
                basePosition=[centre[0], centre[1], WALL_HEIGHT / 2],
                baseOrientation=p.getQuaternionFromEuler([0, 0, math.atan2(vec[1], vec[0])]), physicsClientId=c,
            ))
        goal_visual = p.createVisualShape(p.GEOM_CYLINDER, radius=self.goal_radius, length=0.004,
                                          rgbaColor=GOAL_RGBA, physicsClientId=c)
        self.goal_body = p.createMultiBody(0.0, -1, goal_visual, basePosition=[0, 0, -1], physicsClientId=c)

    # ------------------------------------------------------------------ ground truth
    @property
    def obstacles(self) -> np.ndarray:
        """Wall and partition centre-line segments (K, 2, 2), world frame (walls first)."""
        return self._segments.copy()

    @property
    def true_lidar(self) -> np.ndarray:
        """Noise-free LiDAR ranges of the current step (equal to the observed ones in the nominal task)."""
        return self._true_ranges.copy()

    def clearance(self, xy: Any) -> float:
        """Distance from the point xy to the nearest wall or partition surface (m)."""
        return float(np.min(segment_distance(np.asarray(xy, dtype=np.float64), self._segments) - self._half_thick))

    def body_clearance(self, ranges: Any) -> float:
        """d_h of a scan: min_k (range_k - self_k), the robot's clearance as its LiDAR sees it (m)."""
        return float(np.min(np.asarray(ranges, dtype=np.float64) - self.self_ranges))

    # ------------------------------------------------------------------ state cloning (look-ahead simulation)
    def clone_state(self) -> dict[str, Any]:
        """The whole simulation state: PyBullet's bodies, the task's own variables and its RNGs.

        Step freely, then ``restore_state(state)`` returns to this exact state (later steps are bit-identical),
        e.g. for the oracle look-ahead. Each clone holds a PyBullet state in memory until ``free_state(state)``.
        """
        if self._needs_reset:
            raise RuntimeError("call reset() before clone_state()")
        return {"bullet": p.saveState(physicsClientId=self.client), "goal": self._goal.copy(),
                "pose": self._pose.copy(), "velocity": self._velocity.copy(), "yaw_rate": self._yaw_rate,
                "v_cmd": self._v_cmd, "queue": list(self._queue), "ranges": self._ranges.copy(),
                "true_ranges": self._true_ranges.copy(), "goal_dist": self._goal_dist,
                "perturbation": dict(self.perturbation),
                "rng": copy.deepcopy(self.np_random.bit_generator.state),
                "noise_rng": copy.deepcopy(self._noise_rng.bit_generator.state)}

    def restore_state(self, state: dict[str, Any]) -> None:
        """Return to a state from :meth:`clone_state` (the clone stays valid)."""
        p.restoreState(state["bullet"], physicsClientId=self.client)
        if state["perturbation"] != self.perturbation:
            self.perturbation = dict(state["perturbation"])
            self.robot.scale_dynamics(self.perturbation["mass_scale"], self.perturbation["friction_scale"])
        if not np.array_equal(self._goal, state["goal"]):
            self._goal = state["goal"].copy()
            self._move_goal()
        self._pose[:], self._velocity[:] = state["pose"], state["velocity"]
        self._yaw_rate, self._v_cmd, self._goal_dist = state["yaw_rate"], state["v_cmd"], state["goal_dist"]
        self._queue = collections.deque(state["queue"])
        self._ranges, self._true_ranges = state["ranges"].copy(), state["true_ranges"].copy()
        self.np_random.bit_generator.state = copy.deepcopy(state["rng"])
        self._noise_rng.bit_generator.state = copy.deepcopy(state["noise_rng"])

    def free_state(self, state: dict[str, Any]) -> None:
        """Release a clone's PyBullet state."""
        p.removeState(state["bullet"], physicsClientId=self.client)

    # ------------------------------------------------------------------ Gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Draw a start pose and a goal from self.np_random; the real variant also draws its perturbations."""
        self._start_reset(seed, options)
        xy = self._draw_free_point(self.start_clearance, None)
        yaw = float(self.np_random.uniform(-math.pi, math.pi))
        goal = self._draw_free_point(self.goal_clearance, xy)
        # One integer from np_random seeds the perturbation/noise stream in both variants, so a seed gives the same
        # start and goal in JackalNav and JackalNavReal.
        self._noise_rng = np.random.default_rng(int(self.np_random.integers(2**63)))
        p.restoreState(self._initial_state, physicsClientId=self.client)
        self.perturbation = self.perturbations.draw(self._noise_rng, self.real)
        self.robot.scale_dynamics(self.perturbation["mass_scale"], self.perturbation["friction_scale"])
        self._place(xy, yaw, goal)
        return self._finish_reset()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance dt = 0.1 s. Finite actions outside [-1, 1]^2 are clipped."""
        a = self._start_step(action)  # raises before anything in the simulation changes
        self._v_cmd = min(max(self._v_cmd + ACCEL * a[1] * self.dt, 0.0), V_MAX)
        self._queue.append((self._v_cmd, YAW_RATE * float(a[0])))
        v, w = self._queue.popleft()  # the command of delay_steps steps ago (the queue starts with zeros)
        for _ in range(self.robot.substeps):
            self.robot.command(v, w)
            p.stepSimulation(physicsClientId=self.client)
        self._read_robot()
        last_goal_dist = self._goal_dist
        self._goal_dist = self._distance_to_goal()
        goal_reached = self._goal_dist <= self.goal_radius
        reward = last_goal_dist - self._goal_dist + (1.0 if goal_reached else 0.0)  # eq. 13
        if goal_reached:
            self._goal = self._draw_free_point(self.goal_clearance, self._pose[:2])
            self._move_goal()
            self._goal_dist = self._distance_to_goal()
        info = self._info(goal_reached)
        terminated = info["hazard_dist"] < self.terminate_dist
        if self.render_mode == "human":
            self.render()
        return self._observation(), float(reward), bool(terminated), False, info

    def set_layout(self, robot_xy: Any = None, robot_yaw: float | None = None,
                   goal: Any = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Place the robot (at rest, v_cmd = 0) and/or the goal exactly, after reset(); None keeps the current value."""
        if self._needs_reset:
            raise RuntimeError("call reset() before set_layout()")
        xy = self._pose[:2].copy() if robot_xy is None else np.array(robot_xy, dtype=np.float64)
        goal = self._goal.copy() if goal is None else np.array(goal, dtype=np.float64)
        if xy.shape != (2,) or goal.shape != (2,) or not np.all(np.isfinite(np.r_[xy, goal])):
            raise ValueError(f"robot_xy and goal must be finite (2,) arrays, got {robot_xy!r}, {goal!r}")
        yaw = float(self._pose[2]) if robot_yaw is None else float(robot_yaw)
        self._place(xy, yaw, goal)
        return self._observation(), self._info(goal_reached=False)

    # ------------------------------------------------------------------ helpers
    def _draw_free_point(self, clearance: float, away_from: np.ndarray | None) -> np.ndarray:
        half = self.room_half - clearance
        for _ in range(MAX_TRIES):
            xy = self.np_random.uniform(-half, half, size=2)
            if self.clearance(xy) < clearance:
                continue
            if away_from is not None and math.hypot(*(xy - away_from)) < self.min_goal_dist:
                continue
            return xy
        raise RuntimeError(f"could not place a point with clearance {clearance} m (and {self.min_goal_dist} m from "
                           f"the robot) in {MAX_TRIES} draws; lower the clearances or min_goal_dist, or move partitions")

    def _place(self, xy: np.ndarray, yaw: float, goal: np.ndarray) -> None:
        self._goal = np.array(goal, dtype=np.float64)
        self.robot.reset(float(xy[0]), float(xy[1]), yaw)
        self.robot.command(0.0, 0.0)
        self._v_cmd = 0.0
        self._queue = collections.deque([(0.0, 0.0)] * self.perturbations.delay_steps)
        self._move_goal()
        self._read_robot()
        self._goal_dist = self._distance_to_goal()

    def _move_goal(self) -> None:
        p.resetBasePositionAndOrientation(self.goal_body, [self._goal[0], self._goal[1], 0.003], [0, 0, 0, 1],
                                          physicsClientId=self.client)

    def _read_robot(self) -> None:
        s = self.robot.state()
        self._pose[:] = (s.x, s.y, s.yaw)
        self._velocity[:] = (s.vx, s.vy)
        self._yaw_rate = s.yaw_rate
        self._true_ranges = self._cast_lidar()
        ranges = self._true_ranges.copy()
        if self.real:  # noise and dropped beams (a dropped beam reads "no return", i.e. the maximum range)
            ranges += self._noise_rng.normal(0.0, self.perturbations.lidar_noise_std, size=ranges.shape)
            ranges[self._noise_rng.random(ranges.shape) < self.perturbations.lidar_dropout] = self.lidar_max_dist
            np.clip(ranges, 0.0, self.lidar_max_dist, out=ranges)
        self._ranges = ranges

    def _cast_lidar(self) -> np.ndarray:
        """Ranges of the horizontal beams from the sensor (LIDAR_X ahead of the centre) to walls and partitions."""
        x, y, yaw = self._pose
        c, s = math.cos(yaw), math.sin(yaw)
        origin = np.array([x + LIDAR_X * c, y + LIDAR_X * s, LIDAR_Z])
        angles = yaw + self.beam_angles
        ends = np.column_stack([origin[0] + self.lidar_max_dist * np.cos(angles),
                                origin[1] + self.lidar_max_dist * np.sin(angles), np.full(len(angles), LIDAR_Z)])
        starts = np.tile(origin, (len(angles), 1))
        hits = p.rayTestBatch(starts.tolist(), ends.tolist(), physicsClientId=self.client)
        return np.array([h[2] * self.lidar_max_dist if h[0] >= 0 else self.lidar_max_dist for h in hits])


    def _observation(self) -> np.ndarray:
        yaw = self._pose[2]
        gx, gy = to_body(yaw, self._goal[0] - self._pose[0], self._goal[1] - self._pose[1])
        d = self._goal_dist
        obs = np.concatenate([self._ranges, [
            d,
            gx / d if d > 0 else 0.0, gy / d if d > 0 else 0.0,
            self._v_cmd,
            *to_body(yaw, *self._velocity),
            self._yaw_rate,
        ]])
        np.clip(obs, self._obs_low, self._obs_high, out=obs)
        return obs.astype(np.float32)

    def _info(self, goal_reached: bool) -> dict[str, Any]:
        d_h = self.body_clearance(self._ranges)
        c_step, cost = hazard_costs(d_h, self.hazard_radius)
        contacts = any(p.getContactPoints(self.robot.body, body, physicsClientId=self.client)
                       for body in self.obstacle_bodies)
        return {
            "c_step": c_step,
            "cost": cost,
            "goal_dist": self._goal_dist,
            "hazard_dist": d_h,
            "goal_reached": bool(goal_reached),
            "collision": bool(contacts),
        }


