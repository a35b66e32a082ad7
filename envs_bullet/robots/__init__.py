"""Robots; ROBOTS maps the name used by GoalTask(robot=...) to the class (JackalRobot belongs to NavTask)."""

from envs_bullet.robots.base import PlanarState, Robot
from envs_bullet.robots.car import CarRobot
from envs_bullet.robots.jackal import JackalRobot
from envs_bullet.robots.point import PointRobot

ROBOTS: dict[str, type[Robot]] = {"point": PointRobot, "car": CarRobot}

__all__ = ["ROBOTS", "CarRobot", "JackalRobot", "PlanarState", "PointRobot", "Robot"]

