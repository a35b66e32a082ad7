"""Pieces every PyBullet task here shares: action checking, headless frames, real-time pacing, disconnecting."""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def check_action(action: Any) -> np.ndarray:
    """A 2-D action as float64, clipped to [-1, 1]^2; ValueError (before any simulation change) if it is not
    numeric, not of shape (2,), or not finite."""
    if type(action) is np.ndarray and action.shape == (2,) and action.dtype in _FLOATS:  # a policy's action
        a0, a1 = action.tolist()
        if math.isfinite(a0) and math.isfinite(a1):  # np.clip's result, without its per-call overhead
            return np.array((min(max(a0, -1.0), 1.0), min(max(a1, -1.0), 1.0)))
    try:
        if np.iscomplexobj(np.asarray(action)):
            raise TypeError("complex")
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"action must be real-valued and numeric with shape (2,), got {action!r}") from err
    if a.shape != (2,):
        raise ValueError(f"action must have shape (2,), got shape {a.shape}: {action!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a.tolist()} (NaN or Inf); check the policy output")
    return np.clip(a, -1.0, 1.0)


def rgb_frame(client: int, size: tuple[int, int], target: Sequence[float], distance: float, pitch: float,
              far: float) -> np.ndarray:
    """An (H, W, 3) uint8 frame from TinyRenderer (CPU, no GL: works headless), camera looking at ``target``."""
    width, height = size
    view = p.computeViewMatrixFromYawPitchRoll(
        cameraTargetPosition=list(target), distance=distance, yaw=0.0, pitch=pitch, roll=0.0, upAxisIndex=2
    )
    proj = p.computeProjectionMatrixFOV(fov=60.0, aspect=width / height, nearVal=0.05, farVal=far)
    _, _, rgba, _, _ = p.getCameraImage(
        width, height, view, proj, renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
        physicsClientId=client,
    )
    return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()


def pace(dt: float, last_frame_time: float) -> float:
    """Sleep so that GUI frames come ``dt`` apart (human rendering); returns the new frame time."""
    wait = dt - (time.perf_counter() - last_frame_time)
    if wait > 0:
        time.sleep(wait)
    return time.perf_counter()


def check_open(client: int) -> None:
    """RuntimeError if the env's PyBullet client was released by close()."""
    if client < 0:
        raise RuntimeError("this env is closed (close() released its simulation); make a new one with gymnasium.make")


def disconnect(client: int) -> int:
    """Disconnect a PyBullet client if it is still connected; returns -1 (the closed client id)."""
    if client >= 0:
        try:
            p.disconnect(physicsClientId=client)
        except p.error:
            pass  # already disconnected
    return -1


_QUIET = threading.RLock()  # file descriptors are the process's: one thread redirects them at a time


@contextlib.contextmanager
def quiet_stdout(stderr: bool = False) -> Iterator[None]:
    """Silence what C code prints to file descriptor 1 (e.g. PyBullet's URDF importer) for the block; with
    ``stderr``, descriptor 2 too (e.g. PyBullet's build banner on import). Blocks in several threads (envs made or
    reset on threads) take turns: interleaved, one thread would save another's /dev/null and restore it for good."""
    with _QUIET:
        yield from _quiet(stderr)


def _quiet(stderr: bool) -> Iterator[None]:
    sys.stdout.flush()
    sys.stderr.flush()
    libc = ctypes.CDLL(None)
    libc.fflush(None)
    fds = (1, 2) if stderr else (1,)  # C's stdout (and stderr), whatever sys.stdout is
    saved = [os.dup(fd) for fd in fds]
    try:
        with open(os.devnull, "w") as devnull:
            for fd in fds:
                os.dup2(devnull.fileno(), fd)
            try:
                yield
            finally:
                libc.fflush(None)
                for fd, keep in zip(fds, saved):
                    os.dup2(keep, fd)
    finally:
        for keep in saved:
            os.close(keep)


with quiet_stdout(stderr=True):  # PyBullet's build banner, printed from C on first import
    import pybullet as p  # noqa: E402
