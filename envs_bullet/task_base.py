"""What every task of envs_bullet shares: render arguments, one PyBullet client per env with the project's physics
settings, rgb_array frames and real-time pacing, close (and release on garbage collection), the body frame and the
step-wise cost of a hazard distance.

A task subclasses :class:`PyBulletTask`, calls ``_init_render`` and ``_connect`` in its ``__init__``, and gives its
camera as ``camera`` (target, distance, pitch, far plane).
"""

from __future__ import annotations

import math
import os
import sys

import gymnasium as gym
import numpy as np

from envs_bullet.common import check_action, check_open, disconnect, p, pace, rgb_frame


def to_body(yaw: float, x: float, y: float) -> tuple[float, float]:
    """A world-frame vector (x, y) in the body frame of heading ``yaw``: R(yaw)^T (x, y)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * x + s * y, -s * x + c * y


def hazard_costs(d_h: float, hazard_radius: float) -> tuple[float, float]:
    """c_step = r_h - d_h (section V-A; > 0 inside a hazard) and the CV indicator cost = 1[c_step > 0]."""
    c_step = hazard_radius - d_h
    return c_step, 1.0 if c_step > 0.0 else 0.0


class PyBulletTask(gym.Env[np.ndarray, np.ndarray]):
    """The PyBullet plumbing of a task (see the module docstring)."""

    client: int = -1
    camera: tuple[list[float], float, float, float]  # target, distance, pitch, far plane of rgb_array frames
    _goal: np.ndarray
    _pose: np.ndarray

    @property
    def goal(self) -> np.ndarray:
        """Goal centre (2,), world frame (a copy)."""
        return self._goal.copy()

    @property
    def robot_pose(self) -> np.ndarray:
        """Robot (x, y, yaw), world frame, yaw in [-pi, pi) (a copy)."""
        return self._pose.copy()

    def _start_reset(self, seed: int | None, options: dict | None) -> None:
        """The first part of every reset: the env is open, np_random is re-seeded, and no options are given."""
        check_open(self.client)
        super().reset(seed=seed)
        if options:
            raise ValueError(f"{type(self).__name__}.reset takes no options, got {sorted(options)}; pass options=None")

    def _finish_reset(self) -> tuple[np.ndarray, dict]:
        """The last part of every reset: steps are allowed, the GUI is paced, the first observation and info."""
        self._needs_reset = False
        if self.render_mode == "human":
            self.render()
        return self._observation(), self._info(goal_reached=False)

    def _start_step(self, action) -> np.ndarray:
        """The first part of every step: the env is open and reset, and the action is checked (and clipped)."""
        check_open(self.client)
        a = check_action(action)
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        return a

    def _distance_to_goal(self) -> float:
        return math.hypot(self._goal[0] - self._pose[0], self._goal[1] - self._pose[1])

    def _init_render(self, render_mode: str | None, render_width: int, render_height: int) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        if not (isinstance(render_width, int) and isinstance(render_height, int) and render_width > 0 < render_height):
            raise ValueError(f"render_width and render_height must be positive ints, got {render_width}, {render_height}")
        self.render_mode = render_mode
        self.render_size = (render_width, render_height)
        self._last_frame_time = 0.0

    def _connect(self, physics_dt: float) -> int:
        """A GUI client for render_mode="human" (a display is needed), else DIRECT; gravity, a fixed time step of
        ``physics_dt`` with 10 solver iterations and deterministic pair ordering. Returns the client id."""
        if self.render_mode == "human":
            if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
                raise RuntimeError('render_mode="human" needs a display (DISPLAY is unset); use "rgb_array" headless')
            self.client = p.connect(p.GUI)
            p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=self.client)
        else:
            self.client = p.connect(p.DIRECT)
        if self.client < 0:
            raise RuntimeError(f"could not connect to PyBullet (render_mode={self.render_mode!r})")
        p.resetSimulation(physicsClientId=self.client)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=self.client)
        p.setPhysicsEngineParameter(fixedTimeStep=physics_dt, numSubSteps=0, numSolverIterations=10,
                                    deterministicOverlappingPairs=1, physicsClientId=self.client)
        return self.client

    def render(self) -> np.ndarray | None:
        """rgb_array: an (H, W, 3) uint8 frame from TinyRenderer (no GL). human: paces the GUI to real time."""
        check_open(self.client)
        if self.render_mode == "rgb_array":
            target, distance, pitch, far = self.camera
            return rgb_frame(self.client, self.render_size, target, distance, pitch, far)
        if self.render_mode == "human":
            self._last_frame_time = pace(self.dt, self._last_frame_time)
        return None

    def close(self) -> None:
        self.client = disconnect(getattr(self, "client", -1))

    def __deepcopy__(self, memo):
        raise TypeError(f"a {type(self).__name__} cannot be copied: the copy would share its PyBullet simulation "
                        "(stepping one would move the other); make another with gymnasium.make, or use "
                        "clone_state()/restore_state() on the goal and navigation tasks")

    def __reduce_ex__(self, protocol):
        raise TypeError(f"a {type(self).__name__} cannot be pickled (it holds a PyBullet client); pickle a function "
                        "that makes it instead, as gymnasium's AsyncVectorEnv does")

    def __del__(self) -> None:  # an env dropped without close() still releases its PyBullet client (~28 MiB)
        try:
            self.close()
        except Exception:  # noqa: BLE001 (interpreter shutdown: pybullet may be gone already)
            pass
