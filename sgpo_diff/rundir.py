"""Run directories: one writer at a time, and their progress.csv read safely.

One writer per run directory: an exclusive ``flock`` on ``RUN/.lock``, held for as long as a process trains in
the directory.

The kernel drops the lock when its holder exits, however it exits (SIGKILL included), so a lock file left by a
killed process never blocks anybody: the next writer simply takes the lock. A second live writer gets
:class:`RunDirBusy`, naming the holder's pid (written into the lock file).
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

try:
    import fcntl
except ImportError:  # not POSIX: no locking
    fcntl = None

LOCK_NAME = ".lock"


class RunDirBusy(Exception):
    """Another live process holds the run directory's lock."""


class RunDirLock:
    """``with RunDirLock(run_dir):`` -- the directory's lock, or RunDirBusy at once (it never waits)."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / LOCK_NAME
        self.fd: int | None = None

    def acquire(self) -> RunDirLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                pid = _read_pid(fd)
                os.close(fd)
                raise RunDirBusy(f"run directory {self.path.parent} is being written by another process"
                                 f"{f' (pid {pid})' if pid else ''}; wait for it to finish or stop it first") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing the descriptor drops the flock
            self.fd = None

    def __enter__(self) -> RunDirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path`` (named by pid), then os.replace: never half a file."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def atomic_write_csv(path: str | Path, fieldnames: list[str], rows: list[dict]) -> None:
    """A whole CSV file (the header, then ``rows``) through :func:`atomic_write_text`: a failure part-way, or a
    kill, leaves the old file as it was."""
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=fieldnames)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def holder(run_dir: str | Path) -> int | None:
    """The pid of the live process writing ``run_dir`` (0 if it is locked but the pid is unreadable), or None."""
    path = Path(run_dir) / LOCK_NAME
    if fcntl is None or not path.exists():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return _read_pid(fd) or 0
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _read_pid(fd: int) -> int | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        return int(os.read(fd, 32).decode().strip() or 0) or None
    except (OSError, ValueError):
        return None


def read_progress(path: Path, upto_epoch: int | None = None) -> tuple[list[dict], int]:
    """The complete rows of a progress.csv (every field present, epoch an int), up to ``upto_epoch``; also how
    many rows were left out (cut mid-write by a kill, or after ``upto_epoch``)."""
    text = path.read_text()
    cut = bool(text) and not text.endswith("\n")  # the last line was cut mid-write
    rows = list(csv.DictReader(io.StringIO(text)))
    if cut and rows:
        rows[-1] = {}
    keep = []
    for r in rows:
        try:
            epoch = int(r["epoch"])
        except (KeyError, TypeError, ValueError):
            continue
        if None in r.values() or None in r or (upto_epoch is not None and epoch > upto_epoch):
            continue
        keep.append(r)
    return keep, len(rows) - len(keep)
