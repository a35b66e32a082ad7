"""Robots; ROBOTS maps the name used by GoalTask(robot=...) to the class (JackalRobot belongs to NavTask)."""

from envs_bullet.robots.base import PlanarState, Robot
from envs_bullet.robots.car import CarRobot
from envs_bullet.robots.doggo import DoggoRobot
from envs_bullet.robots.jackal import JackalRobot
from envs_bullet.robots.point import PointRobot

ROBOTS: dict[str, type[Robot]] = {"point": PointRobot, "car": CarRobot, "doggo": DoggoRobot}

__all__ = ["ROBOTS", "CarRobot", "DoggoRobot", "JackalRobot", "PlanarState", "PointRobot", "Robot"]

