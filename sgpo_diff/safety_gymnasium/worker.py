"""The Safety-Gymnasium side of the bridge: one task in its own process, on the worker Python.

Run as ``python -I worker.py PARENT_PID`` by ``sgpo_diff.safety_gymnasium.SafetyGymnasiumEnv``, with Python 3.10
and safety-gymnasium 1.0.0 (gymnasium 0.28, numpy 1.x): it imports neither sgpo_diff nor anything outside the
standard library, numpy and safety_gymnasium. It reads requests on stdin and answers on stdout, one frame each:

    frame = 8-byte header (two big-endian uint32: JSON length, blob length) + UTF-8 JSON + blob

Numbers travel as JSON floats (repr round-trips float64 exactly); a rendered frame travels as the blob. Requests:
``init`` (task, render_mode, width, height, skybox: compile the skybox texture, by default only when
rendering, see ``WithoutSkybox``), ``reset`` (seed), ``step`` (action), ``render``, ``model`` (the MuJoCo model's
sizes), ``bench`` (steps, seed: the bare env's steps/s in this process), ``drop`` (forget the task), ``ping``,
``close``. A worker can hold several tasks, one per ``slot`` (an int in every request but ping and close,
default 0): each is its own Safety-Gymnasium env, and the requests are answered in the order they came, so the
envs of one worker are stepped one after the other without a wait between them. Every step's info
gets ``c_step``, the hazard geometry's step cost r_h - d_h (hazard size minus the xy distance from the agent to
the nearest hazard centre; > 0 inside a hazard), ``hazard_dist`` (d_h) and ``cost`` (Safety-Gymnasium's own cost
of the step). An error is answered as
``{"error": ...}``; the worker exits on ``close``, at the end of its input, and when its parent dies.
"""

import json
import os
import re
import signal
import struct
import sys
import time
import traceback
import warnings


def _die_with_parent(parent: int) -> None:
    """Exit when the parent process is gone, however it goes: the end of stdin ends an idle worker, and a watchdog
    thread ends a busy one once it is re-parented. (Not PR_SET_PDEATHSIG: that follows the thread that started
    the worker, so an env made in a short-lived thread would lose its worker with the thread.)"""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    if os.getppid() != parent:  # the parent died before we got here
        os._exit(0)
    threading.Thread(target=watch, daemon=True).start()


def _read_exact(fd: int, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            raise EOFError
        buf += chunk
    return buf


def _send(fd: int, msg: dict, blob: bytes = b"") -> None:
    head = json.dumps(msg).encode()
    os.write(fd, struct.pack(">II", len(head), len(blob)) + head)
    view = memoryview(blob)
    while view:
        view = view[os.write(fd, view):]


def _plain(x):
    """JSON-able copies of info values (numpy scalars and arrays to floats and lists)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _space(space) -> dict:
    return {"low": space.low.tolist(), "high": space.high.tolist(), "shape": list(space.shape),
            "dtype": str(space.dtype)}


SKYBOX = re.compile(r'<texture type="skybox"[^>]*?(?:/>|>\s*</texture>)')


class WithoutSkybox:
    """What ``safety_gymnasium.world`` sees as ``mujoco`` where nothing is rendered: its models are compiled from
    the world's XML less the skybox texture. Safety-Gymnasium rebuilds its MuJoCo model at every reset, and
    decoding the skybox's six 4 MB PNGs is nearly all of that (1.6 s of a 1.6 s reset of SafetyPointGoal1 on the
    2-core development machine, 0.03 s without). The skybox is only ever drawn: no body, geom, sensor or step
    depends on it (tested: the same rollouts with and without)."""

    def __init__(self, mujoco):
        self._mujoco = mujoco

        class MjModel:
            @staticmethod
            def from_xml_string(xml, *args, **kwargs):
                stripped, n = SKYBOX.subn("", xml)
                return mujoco.MjModel.from_xml_string(stripped if n == 1 else xml, *args, **kwargs)

        self.MjModel = MjModel

    def __getattr__(self, name):
        return getattr(self._mujoco, name)


class Task:
    def __init__(self, task: str, render_mode=None, width: int = 256, height: int = 256, skybox: bool | None = None):
        import numpy as np
        import safety_gymnasium

        if not (render_mode if skybox is None else skybox):
            import mujoco
            import safety_gymnasium.world

            if not isinstance(safety_gymnasium.world.mujoco, WithoutSkybox):
                safety_gymnasium.world.mujoco = WithoutSkybox(mujoco)
        self.np = np
        kw = {"render_mode": render_mode, "width": width, "height": height} if render_mode else {}
        self.env = safety_gymnasium.make(task, **kw).unwrapped  # the Builder: no wrappers; sgpo_diff has the TimeLimit
        hazards = getattr(self.env.task, "hazards", None)
        if hazards is None or not hazards.is_constrained:
            raise ValueError(f"{task} has no constrained hazards: its c_step would not be the hazard geometry's")
        self.hazards = hazards

    def describe(self) -> dict:
        return {"observation_space": _space(self.env.observation_space), "action_space": _space(self.env.action_space),
                "hazard_size": float(self.hazards.size), "num_steps": int(self.env.task.num_steps),
                "render_fps": self.env.metadata.get("render_fps")}

    def model(self) -> dict:
        """The current MuJoCo model's sizes, and whether it has the skybox texture."""
        m = self.env.task.model
        return {"nbody": int(m.nbody), "ngeom": int(m.ngeom), "nsensor": int(m.nsensor), "ntex": int(m.ntex),
                "skybox": bool((m.tex_type == 2).any())}  # mjTEXTURE_SKYBOX

    def _geometry(self, info: dict) -> dict:
        agent = self.env.task.agent
        d = min(agent.dist_xy(p) for p in self.hazards.pos)
        info["hazard_dist"] = float(d)
        info["c_step"] = float(self.hazards.size - d)
        return info

    def reset(self, seed) -> dict:
        obs, info = self.env.reset(seed=seed)
        info = self._geometry(_plain(info))
        info["cost"] = 0.0
        return {"obs": obs.tolist(), "info": info}

    def step(self, action) -> dict:
        obs, reward, cost, terminated, truncated, info = self.env.step(self.np.asarray(action, dtype=self.np.float64))
        info = self._geometry(_plain(info))
        info["cost"] = float(cost)
        return {"obs": obs.tolist(), "reward": float(reward), "terminated": bool(terminated),
                "truncated": bool(truncated), "info": info}

    def bench(self, steps: int, seed: int) -> dict:
        """The bare env's rate: the same loop as the bridge's (random actions, reset at the end), in-process."""
        rng = self.np.random.default_rng(seed)
        low, high = self.env.action_space.low, self.env.action_space.high
        self.env.reset(seed=seed)
        t = time.perf_counter()
        for _ in range(steps):
            _, _, _, term, trunc, _ = self.env.step(rng.uniform(low, high))
            if term or trunc:
                self.env.reset()
        return {"steps_per_s": steps / (time.perf_counter() - t)}


def main() -> None:
    parent = int(sys.argv[1]) if len(sys.argv) > 1 else os.getppid()
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it then closes us
    out = os.dup(1)  # the protocol's channel; anything the libraries print goes to stderr
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    warnings.simplefilter("ignore")
    tasks: dict = {}  # slot -> Task
    while True:
        try:
            head_len, blob_len = struct.unpack(">II", _read_exact(0, 8))
            req = json.loads(_read_exact(0, head_len))
            _read_exact(0, blob_len)
        except EOFError:
            return
        cmd, request_id = req.get("cmd"), req.get("id")

        def reply(msg: dict, blob: bytes = b"", _id=request_id) -> None:  # every answer names its request
            _send(out, {**msg, "id": _id}, blob)

        try:
            if cmd == "close":
                reply({"ok": True})
                return
            if cmd == "ping":  # the bridge's own cost per request
                reply({"ok": True})
                continue
            slot = req.get("slot", 0)
            if cmd == "init":
                if slot in tasks:
                    raise ValueError(f"slot {slot!r} already holds a task")
                tasks[slot] = task = Task(req["task"], req.get("render_mode"), req.get("width", 256),
                                          req.get("height", 256), req.get("skybox"))
                import safety_gymnasium

                reply({**task.describe(), "version": safety_gymnasium.__version__,
                            "python": sys.version.split()[0]})
                continue
            task = tasks.get(slot)
            if task is None:
                reply({"error": f"{cmd!r} before init" if not tasks else f"{cmd!r} for slot {slot!r}, which holds "
                                                                          f"no task"})
            elif cmd == "drop":
                tasks.pop(slot).env.close()
                reply({"ok": True})
            elif cmd == "reset":
                reply(task.reset(req.get("seed")))
            elif cmd == "step":
                reply(task.step(req["action"]))
            elif cmd == "render":
                frame = task.env.render()
                if frame is None:
                    reply({"frame": None})
                else:
                    frame = task.np.ascontiguousarray(frame, dtype=task.np.uint8)
                    reply({"frame": list(frame.shape)}, frame.tobytes())
            elif cmd == "model":
                reply(task.model())
            elif cmd == "bench":
                reply(task.bench(int(req["steps"]), int(req.get("seed", 0))))
            else:
                reply({"error": f"unknown request {cmd!r}"})
        except Exception as e:  # noqa: BLE001 (answered, so the parent raises it with the worker's traceback)
            reply({"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()})


if __name__ == "__main__":
    main()
