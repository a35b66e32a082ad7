"""Run directories: one writer at a time, their files read safely, and nothing written outside them.

A run directory may come from someone else: it is data. Files are read only when they are regular files of a
bounded size (:func:`read_regular`: a FIFO named ``progress.csv`` would block a reader forever), and a process
that writes into a run directory first checks that no symlink in it leads out (:func:`check_contained`), so a
``.lock``, ``checkpoints/`` or ``sweep.json`` that points elsewhere is refused, not written through.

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
import stat
from pathlib import Path

try:
    import fcntl
except ImportError:  # not POSIX: no locking
    fcntl = None

LOCK_NAME = ".lock"
MARKER_NAME = ".sgpo-run"  # written first into every run directory: a folder without it is not a run
MARKER_TEXT = "sgpo-diff run directory (this file marks it; see docs/training.md, Reliability)\n"


class RunDirBusy(Exception):
    """Another live process holds the run directory's lock."""


class RunDirError(ValueError):
    """A file of a run directory that cannot be used safely (not a regular file, too large, a symlink out)."""


MAX_TEXT_BYTES = 256 * 2**20  # progress.csv of a very long run is a few MB; config.yaml is read with a lower bound


def read_regular(path: str | Path, max_bytes: int = MAX_TEXT_BYTES) -> str:
    """The text of ``path`` if it is a regular file of at most ``max_bytes`` (UTF-8; a leading byte-order mark, as
    spreadsheet programs save CSV files, is dropped); RunDirError naming it otherwise (a FIFO, a device, a
    directory; larger; not UTF-8). FileNotFoundError if it does not exist."""
    path = Path(path)
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))  # opening a FIFO this way does not block
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(fd)  # of the file opened, not of a name that may change
        if not stat.S_ISREG(st.st_mode):
            raise RunDirError(f"{path} is not a regular file (a FIFO, a device or a directory); a run's files must be")
        if st.st_size > max_bytes:
            raise RunDirError(f"{path} is {st.st_size:,} bytes, more than the {max_bytes:,} a file of this kind may "
                              f"have")
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise RunDirError(f"{path} is larger than the {max_bytes:,} bytes a file of this kind may have")
    try:
        return data.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError as e:
        raise RunDirError(f"{path} is not UTF-8 text ({e.reason} at byte {e.start})") from None


def check_contained(run_dir: str | Path) -> None:
    """RunDirError if anything under ``run_dir`` is a symlink that leads out of it (or dangles out of it), or is
    neither a file, a directory nor a symlink (a FIFO, a socket, a device): a process about to write into the
    run directory calls this first, so nothing it writes goes elsewhere. ``run_dir`` itself may be a symlink."""
    root = Path(run_dir).resolve()
    if not root.exists():
        return
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            mode = os.lstat(p).st_mode
            if stat.S_ISLNK(mode):
                target = p.resolve()
                if target != root and root not in target.parents:
                    raise RunDirError(f"{p} is a symlink out of the run directory (to {target}); nothing is written "
                                      f"through it: remove it, or use another run directory")
            elif not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
                raise RunDirError(f"{p} is not a regular file or a directory (a FIFO, a socket or a device): remove "
                                  f"it, or use another run directory")


def is_run(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` carries the run marker (:data:`MARKER_NAME`, a regular file, never a symlink)."""
    try:
        return stat.S_ISREG(os.lstat(Path(run_dir) / MARKER_NAME).st_mode)
    except OSError:
        return False


def mark_run(run_dir: str | Path) -> None:
    """Create ``run_dir`` if needed and write its run marker (kept if it is there)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if not is_run(run_dir):
        atomic_write_text(run_dir / MARKER_NAME, MARKER_TEXT)


def has_checkpoint(run_dir: str | Path) -> bool:
    """Whether ``run_dir/checkpoints`` holds ``last.pt`` or an ``epoch_NNNN.pt`` (whether it loads is another
    question: see ``sgpo_diff.checkpoint.load_with_fallback``)."""
    d = Path(run_dir) / "checkpoints"
    return (d / "last.pt").exists() or any(d.glob("epoch_[0-9]*.pt"))


def not_a_run_error(run_dir: str | Path) -> str:
    """The one-line refusal of a non-empty folder without the run marker (it is never cleared)."""
    return (f"{run_dir} exists and is not empty, and it is not an sgpo-diff run directory (no {MARKER_NAME} marker): "
            f"nothing in it is changed or deleted; choose another run name or --logdir/--out, or move it away")


class RunDirLock:
    """``with RunDirLock(run_dir):`` -- the directory's lock, or RunDirBusy at once (it never waits)."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / LOCK_NAME
        self.fd: int | None = None

    def acquire(self) -> RunDirLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:  # never through a symlink (check_contained says more; this holds even without it)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
        except OSError:
            if self.path.is_symlink():
                raise RunDirError(f"{self.path} is a symlink; the lock is never taken through one: remove it") from None
            raise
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


def append_csv_row(path: str | Path, fieldnames: list[str], row: dict) -> None:
    """Append ``row`` to the CSV file ``path`` (made with a header of ``fieldnames`` when new or empty). A file
    written with an older, shorter header is first rewritten under ``fieldnames`` (through
    :func:`atomic_write_csv`: its rows keep their values, the new columns stay empty), so every row stays readable
    under one header; a column the file has and ``fieldnames`` lacks is a ValueError (nothing written)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and path.stat().st_size:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            old = list(reader.fieldnames or [])
            stale = old != list(fieldnames)
            rows = list(reader) if stale else []  # read only where the header must be rewritten
        unknown = [c for c in old if c not in fieldnames]
        if unknown:
            raise ValueError(f"{path} has columns {', '.join(unknown)} this version does not write; "
                             f"move it aside to start a new file")
        if stale:
            atomic_write_csv(path, list(fieldnames), rows)
    new = not path.exists() or path.stat().st_size == 0
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fieldnames, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, "") for k in fieldnames})


def holder(run_dir: str | Path) -> int | None:
    """The pid of the live process writing ``run_dir`` (0 if it is locked but the pid is unreadable), or None."""
    path = Path(run_dir) / LOCK_NAME
    if fcntl is None or not path.exists():
        return None
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOFOLLOW", 0))
    except OSError:  # a symlink: nobody of ours holds it
        return None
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
    text = read_regular(path)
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
