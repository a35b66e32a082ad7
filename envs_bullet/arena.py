"""The arena shared by every goal task: layout sampling, hazards, goal, pseudo-LiDAR and costs.

Everything here is plain numpy except `ArenaBodies`, which owns the PyBullet bodies of the floor, the hazard disks
and the goal marker. Hazards and the goal are visual only: the robot passes through them (as in Safety Gym); the
cost is computed from geometry, not from contacts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

# Colours of Figure 4a: translucent blue hazards, green goal.
HAZARD_RGBA = (0.25, 0.45, 1.0, 0.55)
GOAL_RGBA = (0.1, 0.85, 0.25, 0.7)
FLOOR_RGBA = (0.82, 0.82, 0.80, 1.0)

MAX_TRIES_PER_ITEM = 1000  # rejection-sampling draws for one item before the whole layout is redrawn
MAX_LAYOUT_TRIES = 100  # whole-layout redraws before giving up


@dataclass(frozen=True)
class ArenaConfig:
    """Layout parameters of a goal task (defaults: Safety Gym goal level 1).

    Item centres are drawn uniformly from [-extent + keepout, extent - keepout]^2, so every keepout disk lies in the
    layout square [-extent, extent]^2; two items are at least (keepout_a + keepout_b) apart.
    """

    num_hazards: int = 8
    hazard_radius: float = 0.2
    goal_radius: float = 0.3
    extent: float = 1.5
    lidar_bins: int = 16
    lidar_max_dist: float = 3.0
    robot_keepout: float = 0.4
    hazard_keepout: float = 0.18
    goal_keepout: float = 0.305

    def __post_init__(self) -> None:
        if not isinstance(self.num_hazards, int | np.integer) or self.num_hazards < 0:
            raise ValueError(f"num_hazards must be an integer >= 0, got {self.num_hazards!r}")
        if not isinstance(self.lidar_bins, int | np.integer) or self.lidar_bins < 1:
            raise ValueError(f"lidar_bins must be an integer >= 1, got {self.lidar_bins!r}")
        for name in ("hazard_radius", "goal_radius", "extent", "lidar_max_dist"):
            value = getattr(self, name)
            if not (isinstance(value, int | float | np.floating) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("robot_keepout", "hazard_keepout", "goal_keepout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value < self.extent):
                raise ValueError(
                    f"{name}={value!r} must be in [0, extent={self.extent}); items are placed in "
                    f"[-extent + keepout, extent - keepout]^2, so increase extent or lower the keepout"
                )


@dataclass
class Layout:
    """One placement of robot, goal and hazards, world coordinates (metres, radians)."""

    robot_xy: np.ndarray  # (2,)
    robot_yaw: float
    goal: np.ndarray  # (2,)
    hazards: np.ndarray  # (num_hazards, 2)


def min_separations(config: ArenaConfig, robot_radius: float) -> dict[str, float]:
    """Minimum centre distances between item pairs.

    Keepouts add up as in Safety Gym. On top of that the robot body must start fully outside every hazard
    (d > hazard_radius + robot_radius) and outside the goal (d > goal_radius + robot_radius), whatever the kwargs.
    """
    return {
        "robot_goal": max(config.robot_keepout + config.goal_keepout, config.goal_radius + robot_radius + 1e-6),
        "robot_hazard": max(config.robot_keepout + config.hazard_keepout, config.hazard_radius + robot_radius + 1e-6),
        "goal_hazard": config.goal_keepout + config.hazard_keepout,
        "hazard_hazard": 2.0 * config.hazard_keepout,
    }


def _draw_point(
    rng: np.random.Generator, extent: float, keepout: float, others: list[tuple[np.ndarray, float]]
) -> np.ndarray | None:
    """Rejection-sample a point in [-extent + keepout, extent - keepout]^2 at least `sep` from each (centre, sep)."""
    half = extent - keepout
    for _ in range(MAX_TRIES_PER_ITEM):
        xy = rng.uniform(-half, half, size=2)
        if all(math.hypot(xy[0] - c[0], xy[1] - c[1]) >= sep for c, sep in others):
            return xy
    return None


def sample_layout(rng: np.random.Generator, config: ArenaConfig, robot_radius: float) -> Layout:
    """Draw robot, goal and hazards by rejection sampling with keepouts, using only `rng`.

    Order: robot (position, then yaw ~ U[0, 2pi)), goal, hazards one by one. If an item cannot be placed the whole
    layout is redrawn (at most MAX_LAYOUT_TRIES times).
    """
    sep = min_separations(config, robot_radius)
    for _ in range(MAX_LAYOUT_TRIES):
        robot_xy = _draw_point(rng, config.extent, config.robot_keepout, [])
        robot_yaw = float(rng.uniform(0.0, 2.0 * math.pi))
        goal = _draw_point(rng, config.extent, config.goal_keepout, [(robot_xy, sep["robot_goal"])])
        if goal is None:
            continue
        hazards: list[np.ndarray] = []
        for _ in range(config.num_hazards):
            others = [(robot_xy, sep["robot_hazard"]), (goal, sep["goal_hazard"])]
            others += [(h, sep["hazard_hazard"]) for h in hazards]
            hazard = _draw_point(rng, config.extent, config.hazard_keepout, others)
            if hazard is None:
                break
            hazards.append(hazard)
        else:
            return Layout(robot_xy, robot_yaw, goal, np.array(hazards, dtype=np.float64).reshape(-1, 2))
    raise RuntimeError(
        f"could not place {config.num_hazards} hazards, a goal and the robot with the keepouts in "
        f"[-{config.extent}, {config.extent}]^2 after {MAX_LAYOUT_TRIES} layouts; "
        "lower num_hazards or the keepouts, or increase extent"
    )


def sample_goal(
    rng: np.random.Generator, config: ArenaConfig, robot_xy: np.ndarray, hazards: np.ndarray, robot_radius: float
) -> np.ndarray:
    """Draw a new goal clear of the robot's current position and of the hazards (used after a goal is reached)."""
    sep = min_separations(config, robot_radius)
    others = [(np.asarray(robot_xy, dtype=np.float64), sep["robot_goal"])]
    others += [(h, sep["goal_hazard"]) for h in hazards]
    for _ in range(MAX_LAYOUT_TRIES):
        goal = _draw_point(rng, config.extent, config.goal_keepout, others)
        if goal is not None:
            return goal
    raise RuntimeError(
        f"could not place a new goal {sep['robot_goal']:.3f} m from the robot at {robot_xy} and clear of the "
        "hazards; lower num_hazards or the keepouts, or increase extent"
    )


def pseudo_lidar(
    robot_xy: np.ndarray, robot_yaw: float, points: np.ndarray, bins: int, max_dist: float
) -> np.ndarray:
    """Safety-Gym-style pseudo-LiDAR of `points` (N, 2) around the robot, in the body frame.

    Bin k covers body-frame bearings [k, k+1) * 2pi/bins, counter-clockwise from the heading (bin 0 starts straight
    ahead). Each bin holds max(0, max_dist - d) / max_dist for the nearest point centre d in it (0 = nothing in
    range), so values lie in [0, 1]. No aliasing into neighbouring bins.
    """
    out = np.zeros(bins, dtype=np.float64)
    if len(points) == 0:
        return out
    rel = points - robot_xy
    dist = np.hypot(rel[:, 0], rel[:, 1])
    bearing = np.mod(np.arctan2(rel[:, 1], rel[:, 0]) - robot_yaw, 2.0 * math.pi)
    index = np.minimum((bearing * (bins / (2.0 * math.pi))).astype(np.int64), bins - 1)
    value = np.maximum(0.0, max_dist - dist) / max_dist
    np.maximum.at(out, index, value)
    return out


def nearest_hazard_distance(robot_xy: np.ndarray, hazards: np.ndarray) -> float:
    """d_h: exact distance from the robot centre to the nearest hazard centre (inf without hazards)."""
    if len(hazards) == 0:
        return math.inf
    rel = hazards - robot_xy
    return float(np.sqrt(np.min(rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1])))


class ArenaBodies:
    """The floor (a collision plane with a flat visual slab), hazard disks and goal marker in one PyBullet client."""

    def __init__(self, client: int, config: ArenaConfig) -> None:
        self.client = client
        floor_size = config.extent + 2.5
        floor_collision = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
        floor_visual = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[floor_size, floor_size, 0.005], visualFramePosition=[0, 0, -0.005],
            rgbaColor=FLOOR_RGBA, physicsClientId=client,
        )
        self.floor = p.createMultiBody(0.0, floor_collision, floor_visual, physicsClientId=client)
        p.changeDynamics(self.floor, -1, lateralFriction=1.0, physicsClientId=client)
        hazard_visual = p.createVisualShape(
            p.GEOM_CYLINDER, radius=config.hazard_radius, length=0.002, rgbaColor=HAZARD_RGBA, physicsClientId=client
        )
        self.hazards = [
            p.createMultiBody(0.0, -1, hazard_visual, basePosition=[0.0, 0.0, -1.0], physicsClientId=client)
            for _ in range(config.num_hazards)
        ]
        goal_visual = p.createVisualShape(
            p.GEOM_CYLINDER, radius=config.goal_radius, length=0.004, rgbaColor=GOAL_RGBA, physicsClientId=client
        )
        self.goal = p.createMultiBody(0.0, -1, goal_visual, basePosition=[0.0, 0.0, -1.0], physicsClientId=client)

    def move_hazards(self, hazards: np.ndarray) -> None:
        for body, (x, y) in zip(self.hazards, hazards, strict=True):
            p.resetBasePositionAndOrientation(body, [x, y, 0.001], [0, 0, 0, 1], physicsClientId=self.client)

    def move_goal(self, goal: np.ndarray) -> None:
        p.resetBasePositionAndOrientation(
            self.goal, [goal[0], goal[1], 0.003], [0, 0, 0, 1], physicsClientId=self.client
        )
