"""A stand-in for the Safety-Gymnasium worker that speaks its protocol (standard library only) and misbehaves as
``STUB_MODE`` says, for the bridge's tests of stale, garbled and missing answers.

Modes: ok (a 2-D task, answers correctly), late (answers every reset after STUB_DELAY seconds), split (sends the
first 12 bytes of every reset's answer, the rest after STUB_DELAY seconds), junk (prints text on stdout at the
first step), badjson, badutf8, notdict, nokeys (the first step's answer), wrongid (answers step with the id of the
request before), nogl (answers render as MuJoCo's renderer fails without an OpenGL back end).
Like the worker it holds one task per ``slot``; an observation is [slot, steps since the slot's reset], so each
env's answers can be told apart.
"""

import json
import os
import struct
import sys
import time

MODE, DELAY = os.environ.get("STUB_MODE", "ok"), float(os.environ.get("STUB_DELAY", "0"))
BOX = {"low": [-1.0, -1.0], "high": [1.0, 1.0], "shape": [2], "dtype": "float64"}


def read_exact(n):
    buf = b""
    while len(buf) < n:
        chunk = os.read(0, n - len(buf))
        if not chunk:
            sys.exit(0)
        buf += chunk
    return buf


def send_raw(head: bytes):
    os.write(1, struct.pack(">II", len(head), 0) + head)


def send(msg):
    send_raw(json.dumps(msg).encode())


previous = None
steps = {}  # slot -> steps since its reset (a slot's answers say which slot and step they are)
while True:
    head_len, blob_len = struct.unpack(">II", read_exact(8))
    req = json.loads(read_exact(head_len))
    read_exact(blob_len)
    cmd, rid, slot = req["cmd"], req.get("id"), req.get("slot", 0)
    obs = {"obs": [float(slot), float(steps.get(slot, 0))], "info": {"cost": 0.0, "c_step": -0.5, "hazard_dist": 0.7}}
    if cmd == "close":
        send({"ok": True, "id": rid})
        sys.exit(0)
    if cmd == "init":
        steps[slot] = 0
        send({"observation_space": BOX, "action_space": BOX, "hazard_size": 0.2, "id": rid})
    elif cmd == "drop":
        send({"ok": True, "id": rid} if steps.pop(slot, None) is not None else
             {"error": f"'drop' for slot {slot!r}, which holds no task", "id": rid})
    elif cmd == "reset":
        if MODE == "late":
            time.sleep(DELAY)
        steps[slot] = 0
        answer = {**obs, "obs": [float(slot), 0.0], "id": rid}
        if MODE == "split":  # the frame's first bytes, then the rest after STUB_DELAY seconds
            head = json.dumps(answer).encode()
            frame = struct.pack(">II", len(head), 0) + head
            os.write(1, frame[:12])
            time.sleep(DELAY)
            os.write(1, frame[12:])
        else:
            send(answer)
    elif cmd == "step":
        steps[slot] = steps.get(slot, 0) + 1
        step = {**obs, "obs": [float(slot), float(steps[slot])], "reward": 0.0, "terminated": False,
                "truncated": False, "id": rid}
        if MODE == "junk":
            os.write(1, b"Some library says hello on stdout\n")
        elif MODE == "badjson":
            send_raw(b"{not json")
        elif MODE == "badutf8":
            send_raw(b"\xff\xfe\xfd")
        elif MODE == "notdict":
            send([1, 2, 3])
        elif MODE == "nokeys":
            send({"obs": [0.0, 0.0], "id": rid})
        elif MODE == "wrongid":
            send({**step, "id": previous})
        else:
            send(step)
    elif cmd == "render" and MODE == "nogl":
        send({"error": "FatalError: an OpenGL platform library has not been loaded into this process, this most "
                       "likely means that a valid OpenGL context has not been created before mjr_makeContext was "
                       "called", "id": rid})
    else:
        send({"error": f"unknown request {cmd!r}", "id": rid})
    previous = rid
