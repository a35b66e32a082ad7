"""Safety-Gymnasium's tasks through sgpo-diff: each env is a bridge to a worker process on its own Python.

Safety-Gymnasium 1.0.0 pins gymnasium 0.28 and numpy 1.x and installs on Python 3.10 only; sgpo-diff needs
gymnasium >= 1.1. The two cannot share a process, so ``SafetyGymnasiumEnv`` (a Gymnasium 1.x env) starts
``worker.py`` on the worker Python and exchanges observations, actions and infos with it over a pipe (exact
float64, see worker.py). ``import sgpo_diff`` registers ``sgpo_diff/Safety<Robot>Goal1-v0`` for the robots of
``ROBOTS`` (the Goal tasks whose cost comes from hazards alone); registering starts no worker, making an env does.

The worker Python is ``$SGPO_SAFETY_GYMNASIUM_PYTHON`` if set, else the one of ``default_venv()``
(``.venv-safety-gymnasium/`` in a checkout, else the user cache), which
``python -m sgpo_diff.safety_gymnasium install`` (in a checkout: ``make safety-gymnasium``) creates.

Spec (as Safety-Gymnasium's task, plus): ``info["cost"]``, Safety-Gymnasium's own cost of the step (1 or 0);
``info["c_step"]`` = r_h - d_h, the hazard size (0.2) minus the xy distance from the agent to the nearest hazard
centre, so that c_step > 0 exactly when the step costs; ``info["hazard_dist"]`` = d_h. Episodes are truncated at
1000 steps. A vector env of these envs is stepped in parallel with ``vector: threads`` (the tasks' default in
``configs/tasks.yaml``), its envs four to a worker process (``envs_per_worker``, also a default there).
"""

from __future__ import annotations

import collections
import json
import os
import select
import struct
import subprocess
import tempfile
import threading
from pathlib import Path

import gymnasium as gym
import numpy as np

ENV_VAR = "SGPO_SAFETY_GYMNASIUM_PYTHON"
VERSION = "1.0.0"              # the safety-gymnasium the worker is made for
WORKER_PYTHON = "3.10"         # the Python it installs on
ROBOTS = ("Point", "Car", "Racecar", "Doggo", "Ant")
TASKS = tuple(f"Safety{robot}Goal1-v0" for robot in ROBOTS)
EPISODE_STEPS = 1000
WORKER = Path(__file__).with_name("worker.py")
TIMEOUT_S = 120.0              # a worker that does not answer a request in this time is an error


class WorkerError(RuntimeError):
    """The worker is missing, could not start, died, or answered with an error; the message says what to do."""


def default_venv() -> Path:
    """Where ``install`` puts the worker's venv: ``.venv-safety-gymnasium`` at the root of a source checkout,
    else ``$XDG_CACHE_HOME/sgpo-diff/venv-safety-gymnasium`` (default ``~/.cache``)."""
    root = Path(__file__).resolve().parents[2]
    if (root / "pyproject.toml").is_file() and (root / "sgpo_diff").is_dir():
        return root / ".venv-safety-gymnasium"
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "sgpo-diff" / "venv-safety-gymnasium"


def worker_python() -> Path:
    """The worker's Python: ``$SGPO_SAFETY_GYMNASIUM_PYTHON``, else ``default_venv()/bin/python``. WorkerError (one
    line, saying what to run) if there is none."""
    given = os.environ.get(ENV_VAR)
    if given:
        path = Path(given)
        if not path.is_file():
            raise WorkerError(f"{ENV_VAR}={given} is not a file; point it at the python of a Python {WORKER_PYTHON} "
                              f"environment with safety-gymnasium=={VERSION}, or unset it")
        return path
    path = default_venv() / "bin" / "python"
    if not path.is_file():
        raise WorkerError(f"no Safety-Gymnasium worker at {path.parent.parent}: run `python -m "
                          f"sgpo_diff.safety_gymnasium install` (in a checkout: make safety-gymnasium), or set "
                          f"{ENV_VAR} to a Python {WORKER_PYTHON} with safety-gymnasium=={VERSION}")
    return path


def register_envs() -> None:
    """Register ``sgpo_diff/<task>`` for every task of TASKS (idempotent; starts nothing)."""
    for task in TASKS:
        if f"sgpo_diff/{task}" not in gym.registry:
            gym.register(id=f"sgpo_diff/{task}", entry_point="sgpo_diff.safety_gymnasium:SafetyGymnasiumEnv",
                         kwargs={"task": task}, max_episode_steps=EPISODE_STEPS)


def _space(d: dict) -> gym.spaces.Box:
    return gym.spaces.Box(np.array(d["low"], d["dtype"]), np.array(d["high"], d["dtype"]), tuple(d["shape"]),
                          np.dtype(d["dtype"]))


MAX_HEAD = 64 * 2**20   # bytes: the JSON part of an answer (an observation, an info dict)
MAX_BLOB = 512 * 2**20  # bytes: a rendered frame
# what MuJoCo's renderer says in the worker when no OpenGL back end loads (GLFW without a display, EGL, OSMesa)
GL_MISSING = ("OpenGL", "mjr_makeContext", "gladLoadGL", "EGL", "OSMesa", "GLFW")


class Worker:
    """One worker process and its pipe: ``request(cmd, **fields) -> (reply, blob)``."""

    def __init__(self, python: Path, timeout_s: float = TIMEOUT_S, capacity: int = 1):
        self.python, self.timeout_s, self.capacity = Path(python), timeout_s, capacity
        self.owner = os.getpid()  # a forked child (AsyncVectorEnv) must not share its parent's pipes
        self.slots: set[int] = set()  # the slots of the envs that use this worker
        self.next_slot = 0
        self.stderr = tempfile.TemporaryFile()
        try:
            self.proc = subprocess.Popen([str(python), "-I", str(WORKER), str(os.getpid())], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=self.stderr, bufsize=0)
        except OSError as e:
            raise WorkerError(f"cannot start the Safety-Gymnasium worker {python}: {e}") from None
        self.pid = self.proc.pid
        self._mark = 0  # an error shows the worker's stderr since its last answer (not the chatter before)
        self._next_id = 0  # every request is numbered and its answer must carry the number
        self.broken: str | None = None  # set once the pipe can no longer be trusted: every later request fails
        # the envs of a shared worker send from their own threads: requests go out under one lock, the answers
        # (which come in the order of the requests) are read under another by whichever thread waits, each kept
        # for the thread whose request it answers
        self._send_lock, self._read_lock = threading.Lock(), threading.Lock()
        self._due: collections.deque[tuple[int, str]] = collections.deque()  # (id, cmd) sent, not yet answered
        self._answers: dict[int, tuple[dict, bytes]] = {}
        self._in_frame = False  # some of an answer has come and the rest is still to be read (_read_answer)
        self._abandoned: set[int] = set()  # requests whose caller stopped waiting (a Ctrl-C): answers read, dropped

    def _stderr_tail(self, lines: int = 3) -> str:
        self.stderr.seek(self._mark)
        text = [ln for ln in self.stderr.read().decode(errors="replace").splitlines() if ln.strip()]
        return " | ".join(text[-lines:])

    def _dead(self, what: str) -> WorkerError:
        """The error for a worker that closed its pipe (``what`` empty: it exits, so wait for its code) or did not
        answer in time (``what`` says how long)."""
        code = self.proc.poll()
        if code is None and not what:
            try:
                code = self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        state = f"exited with code {code}" if code is not None else ("stopped answering" if what else
                                                                       "closed its pipe")
        tail = self._stderr_tail()
        return WorkerError(f"Safety-Gymnasium worker (pid {self.pid}) {state} {what}" + (f": {tail}" if tail else ""))

    def _read(self, n: int) -> bytes:
        fd, buf = self.proc.stdout.fileno(), b""
        while len(buf) < n:
            ready, _, _ = select.select([fd], [], [], self.timeout_s)
            if not ready:
                raise self._dead(f"within {self.timeout_s:g} s")
            chunk = os.read(fd, n - len(buf))
            if not chunk:
                raise self._dead("")
            buf += chunk
            self._in_frame = True
        return buf

    def _break(self, error: WorkerError) -> WorkerError:
        """After a time-out or a garbled answer the pipe may still hold a late or partial reply, which must never be
        taken for the next one: the worker is stopped and every later request fails with this error."""
        self.broken = str(error)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        return error

    def request(self, cmd: str, **fields) -> tuple[dict, bytes]:
        with self._send_lock:
            if self.broken:
                raise WorkerError(f"{self.broken} (the worker was stopped then; make a new env)")
            self._next_id += 1
            rid = self._next_id
            head = json.dumps({"cmd": cmd, "id": rid, **fields}).encode()
            try:
                self.proc.stdin.write(struct.pack(">II", len(head), 0) + head)
            except (BrokenPipeError, ValueError, OSError):
                raise self._break(self._dead("")) from None
            self._due.append((rid, cmd))
        try:
            with self._read_lock:
                while rid not in self._answers:
                    if self.broken:
                        raise WorkerError(f"{self.broken} (the worker was stopped then; make a new env)")
                    try:
                        self._read_answer()
                    except WorkerError as e:
                        raise self._break(e) from None
                reply, blob = self._answers.pop(rid)
        except KeyboardInterrupt:
            # a Ctrl-C while the answer was awaited: the request stays due, and its answer is read off the pipe by
            # the next request that waits, and dropped (one cut off part-way stopped the worker: _read_answer)
            self._abandoned.add(rid)
            self._answers.pop(rid, None)
            raise
        if "error" in reply:
            raise WorkerError(f"Safety-Gymnasium worker: {reply['error']}")
        self._mark = self.stderr.seek(0, os.SEEK_END)
        return reply, blob

    def _read_answer(self) -> None:
        """Read one answer: that of the oldest request not yet answered (WorkerError if it is anything else).

        A Ctrl-C (KeyboardInterrupt) before its first byte leaves the pipe as it was; one after it leaves the rest
        of the frame in the pipe, where it would be read as the next answer, so the worker is stopped then."""
        cmd, self._in_frame = self._due[0][1], False
        try:
            self._read_frame()
            self._in_frame = False
        except KeyboardInterrupt:
            if self._in_frame:
                self._break(WorkerError(f"Safety-Gymnasium worker (pid {self.pid}): a Ctrl-C cut off the reading "
                                        f"of its answer to {cmd!r} part-way"))
            raise

    def _read_frame(self) -> None:
        rid, cmd = self._due[0]
        head_len, blob_len = struct.unpack(">II", self._read(8))
        if head_len > MAX_HEAD or blob_len > MAX_BLOB:
            raise WorkerError(f"Safety-Gymnasium worker (pid {self.pid}) wrote {head_len:,} + {blob_len:,} "
                              f"bytes of frame header, which is not the bridge's protocol (something else "
                              f"printed to its stdout?)")
        raw = self._read(head_len)
        try:
            reply = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise WorkerError(f"Safety-Gymnasium worker (pid {self.pid}) answered {cmd!r} with a frame that "
                              f"is not UTF-8 JSON: {raw[:60]!r}") from None
        if not isinstance(reply, dict):
            raise WorkerError(f"Safety-Gymnasium worker (pid {self.pid}) answered {cmd!r} with a "
                              f"{type(reply).__name__}, not an object")
        if reply.get("id") != rid:
            raise WorkerError(f"Safety-Gymnasium worker (pid {self.pid}) answered request {reply.get('id')!r} "
                              f"where {rid} ({cmd!r}) was due")
        blob = self._read(blob_len) if blob_len else b""
        self._due.popleft()
        if rid in self._abandoned:
            self._abandoned.discard(rid)
        else:
            self._answers[rid] = (reply, blob)

    def answer(self, cmd: str, keys: tuple[str, ...], **fields) -> tuple[dict, bytes]:
        """:meth:`request`, and WorkerError (the worker stopped) if the answer lacks one of ``keys``."""
        reply, blob = self.request(cmd, **fields)
        missing = [k for k in keys if k not in reply]
        if missing:
            raise self._break(WorkerError(f"Safety-Gymnasium worker (pid {self.pid}) answered {cmd!r} without "
                                          f"{', '.join(missing)}"))
        return reply, blob

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.request("close")
            except WorkerError:
                pass
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout, self.stderr):
            try:
                f.close()
            except OSError:
                pass


_POOL_LOCK = threading.Lock()
_OPEN: list[Worker] = []  # shared workers that still take envs (fewer than their capacity made so far)


def check_envs_per_worker(k) -> int:
    """``k`` if it is an int >= 1 (not a bool), else ValueError saying so."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"envs_per_worker must be an int >= 1, got {k!r}")
    return k


def _lease(python: Path, timeout_s: float, per_worker: int) -> tuple[Worker, int]:
    """A worker and a slot in it for a new env: an open shared worker of this process with the same Python,
    time-out and capacity, else a new one. A worker takes ``per_worker`` envs in all, in the order they are made
    (the envs of a vector env made one after the other share workers in groups), and none after that."""
    with _POOL_LOCK:
        _OPEN[:] = [w for w in _OPEN if w.owner == os.getpid() and not w.broken]  # a full worker left at once
        worker = next((w for w in _OPEN if (w.python, w.timeout_s, w.capacity) == (Path(python), timeout_s,
                                                                                  per_worker)), None)
        if worker is None:
            worker = Worker(python, timeout_s, per_worker)
            _OPEN.append(worker)
        slot = worker.next_slot
        worker.next_slot += 1
        worker.slots.add(slot)
        if worker.next_slot == worker.capacity:
            _OPEN.remove(worker)
        return worker, slot


def _release(worker: Worker, slot: int) -> None:
    """The env of ``slot`` is closed: its task is dropped, and the worker closed with its last env."""
    with _POOL_LOCK:
        worker.slots.discard(slot)
        last = not worker.slots
        if last and worker in _OPEN:
            _OPEN.remove(worker)
    if last:
        worker.close()
    elif worker.proc.poll() is None and not worker.broken:
        try:
            worker.request("drop", slot=slot)
        except WorkerError:
            pass


class SafetyGymnasiumEnv(gym.Env):
    """A Safety-Gymnasium task (``task``, e.g. ``SafetyPointGoal1-v0``) run by a worker process.

    Observation and action: the task's own Boxes (float64). Reward: the task's. ``info["cost"]``: its cost
    (1 or 0 per step, a CV); ``info["c_step"]`` = hazard size - distance to the nearest hazard (> 0 exactly
    when the step costs); ``info["hazard_dist"]``. Terminated: the task's own ends (e.g. a fallen Doggo);
    truncated after 1000 steps by the registration's TimeLimit. ``render_mode="rgb_array"``: frames of
    ``width`` x ``height`` from MuJoCo (set ``MUJOCO_GL``, e.g. ``egl``, where there is no display).
    ``skybox``: compile the skybox texture into the task's model (default: only with a ``render_mode``); it is
    only ever drawn, and decoding it is most of a reset's time (worker.WithoutSkybox).
    ``envs_per_worker``: envs made one after the other in this process share a worker process, this many to a
    worker (default 1: a worker each). A shared worker steps its envs one after the other, each its own task
    with its own seed, so the transitions are the same; with ``vector: threads`` the envs of a vector env send
    their requests at once and each worker works through its queue without waiting between steps.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: str = "SafetyPointGoal1-v0", render_mode: str | None = None, width: int = 256,
                 height: int = 256, timeout_s: float = TIMEOUT_S, skybox: bool | None = None,
                 envs_per_worker: int = 1):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        check_envs_per_worker(envs_per_worker)
        self.task, self.render_mode = task, render_mode
        self._worker = None
        self._worker, self._slot = _lease(worker_python(), timeout_s, envs_per_worker)
        try:
            info, _ = self._request("init", ("observation_space", "action_space", "hazard_size"), task=task,
                                    render_mode=render_mode, width=width, height=height,
                                    skybox=None if skybox is None else bool(skybox))
        except WorkerError:
            self.close()
            raise
        self.observation_space = _space(info["observation_space"])
        self.action_space = _space(info["action_space"])
        self.hazard_size, self.worker_info = info["hazard_size"], info
        if info.get("render_fps"):
            self.metadata = {**self.metadata, "render_fps": info["render_fps"]}

    def _request(self, cmd: str, keys: tuple[str, ...], **fields) -> tuple[dict, bytes]:
        """This env's request to its worker (to its task's slot)."""
        if self._worker is None:
            raise WorkerError(f"this {self.task} env is closed; make another with gymnasium.make('sgpo_diff/"
                              f"{self.task}')")
        return self._worker.answer(cmd, keys, slot=self._slot, **fields)

    @property
    def worker_pid(self) -> int:
        return self._worker.pid

    def _obs(self, values: list) -> np.ndarray:
        return np.asarray(values, dtype=self.observation_space.dtype)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # the task's layout comes from this seed; without one, the worker's own stream goes on
        reply, _ = self._request("reset", ("obs", "info"), seed=None if seed is None else int(seed))
        return self._obs(reply["obs"]), reply["info"]

    def step(self, action):
        if np.iscomplexobj(action):
            raise TypeError("action must be real, got a complex array")
        a = np.asarray(action, dtype=np.float64).reshape(self.action_space.shape)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a}")
        reply, _ = self._request("step", ("obs", "reward", "terminated", "truncated", "info"), action=a.tolist())
        return (self._obs(reply["obs"]), reply["reward"], reply["terminated"], reply["truncated"],
                reply["info"])

    def render(self):
        if self.render_mode is None:
            return None
        try:
            reply, blob = self._request("render", ("frame",))
        except WorkerError as e:
            if any(k in str(e) for k in GL_MISSING):
                raise WorkerError(f"rendering {self.task} needs an OpenGL back end for MuJoCo and none could be "
                                  f"loaded (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}): on a machine without a "
                                  "display, set MUJOCO_GL=egl (a GPU driver's libEGL) or MUJOCO_GL=osmesa (software: "
                                  "install OSMesa, e.g. apt install libosmesa6) for the command") from None
            raise
        if reply["frame"] is None:
            return None
        return np.frombuffer(blob, np.uint8).reshape(reply["frame"]).copy()

    def model(self) -> dict:
        """The worker's current MuJoCo model: ``nbody``, ``ngeom``, ``nsensor``, ``ntex`` and ``skybox`` (whether
        it has the skybox texture)."""
        return self._request("model", ("nbody", "ngeom", "nsensor", "ntex", "skybox"))[0]

    def bench(self, steps: int, seed: int = 0) -> float:
        """The bare task's steps/s, measured inside the worker (the same loop as a bridged run)."""
        return float(self._request("bench", ("steps_per_s",), steps=int(steps), seed=int(seed))[0]["steps_per_s"])

    def close(self):
        if self._worker is not None:
            worker, self._worker = self._worker, None
            _release(worker, self._slot)

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 (interpreter shutdown)
            pass

    def __deepcopy__(self, memo):
        raise TypeError(f"a {type(self).__name__} owns a worker process and cannot be copied; make another "
                        f"with gymnasium.make('sgpo_diff/{self.task}')")

    def __reduce__(self):
        raise TypeError(f"a {type(self).__name__} owns a worker process and cannot be pickled; pickle a function "
                        f"that makes it instead (as gymnasium's AsyncVectorEnv does)")
