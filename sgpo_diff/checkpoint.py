"""Checkpoints that are data, not code: written so that ``torch.load(..., weights_only=True)`` reads them, read only
that way, checked, and with a fall-back to the newest intact ``epoch_NNNN.pt`` when ``last.pt`` is damaged.

A checkpoint is a dict of tensors, state dicts and plain Python values. numpy arrays (collector state, RRL's
replay, numpy's RNG state) are stored as ``{"__ndarray__": tensor}`` and come back as numpy arrays with their
dtype, so resuming stays bit-exact. Loading never unpickles anything else: a file holding any other Python object
(e.g. a callable planted in a shared run directory) is refused with :class:`CheckpointError` and nothing in it runs.

Files written before this format pickled numpy objects; they are refused with the one-off command that converts a
file you trust: ``python -m sgpo_diff.checkpoint convert PATH`` (it loads PATH once with full unpickling, so only
for files you wrote yourself).
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sgpo_diff.config import TrainConfig
from sgpo_diff.errors import one_line

FORMAT = 2  # the "format" entry of every checkpoint written by save()
_ND = "__ndarray__"


class CheckpointError(Exception):
    """A checkpoint that cannot be used: missing, damaged, of another format, or holding code."""


class CheckpointRefused(CheckpointError):
    """A checkpoint that is not loaded because of what it holds (Python objects, or numpy pickles of the older
    format), not because it is damaged: nothing falls back from it."""


def encode(obj: Any) -> Any:
    """numpy arrays and scalars -> tensors and Python scalars, recursively through dicts, lists and tuples."""
    if isinstance(obj, np.ndarray):
        return {_ND: torch.from_numpy(np.ascontiguousarray(obj).copy())}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: encode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [encode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(encode(v) for v in obj)
    return obj


def decode(obj: Any) -> Any:
    """The inverse of :func:`encode`."""
    if isinstance(obj, dict):
        if len(obj) == 1 and _ND in obj:
            return obj[_ND].numpy()
        return {k: decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(decode(v) for v in obj)
    return obj


def save(path: Path, state: dict) -> None:
    """Write ``state`` (encoded) to a temporary file beside ``path``, then os.replace: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        torch.save({"format": FORMAT, **encode(state)}, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:  # a full disk or a file-size limit: torch says "failed writing"
        tmp.unlink(missing_ok=True)
        kept = f"; the previous {path.name} is kept" if path.exists() else ""
        raise CheckpointError(f"cannot write checkpoint {path}: no space left on the device, or a file-size limit "
                              f"({' '.join(str(e).split())[:160]}){kept}") from None


FULL_KEYS = ("policy", "normalizer", "algo", "counters")  # the mappings every training checkpoint holds


def load(path: Path, mmap: bool = False, required: tuple[str, ...] = FULL_KEYS) -> dict:
    """Read a checkpoint with ``weights_only=True``; CheckpointError (naming the file) if it is missing, damaged,
    of an older format, lacks one of the ``required`` mappings, or holds anything but tensors and plain values.
    (An actor file, ``sgpo_diff.agent``, is read with its own ``required``.)"""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not zipfile.is_zipfile(path):  # torch.save writes zip archives; anything else is not one of ours
        raise CheckpointError(f"checkpoint {path} is damaged (not a torch zip archive: "
                              f"{'empty' if path.stat().st_size == 0 else 'truncated or another format'})")
    _check_crcs(path)
    try:
        state = torch.load(path, weights_only=True, map_location="cpu", mmap=mmap)
    except pickle.UnpicklingError as e:
        msg = str(e)
        if "Weights only load failed" in msg:
            found = re.search(r"GLOBAL ([\w.]+)", msg)
            what = f" ({found.group(1)})" if found else ""
            if found and found.group(1).startswith("numpy"):
                raise CheckpointRefused(
                    f"checkpoint {path} was written by an older sgpo-diff (it pickles numpy objects{what}) and is "
                    f"not loaded. Converting unpickles it, which runs any code it holds: only if you wrote it yourself "
                    f"or otherwise trust it, convert it once with: python -m sgpo_diff.checkpoint convert "
                    f"{_quote(path)}") from None
            raise CheckpointRefused(f"checkpoint {path} holds Python objects other than tensors and plain values"
                                  f"{what}; it is refused and nothing in it was run") from None
        raise CheckpointError(f"checkpoint {path} is damaged ({one_line(e, 160)})") from None
    except Exception as e:  # noqa: BLE001 (a damaged file raises anything from zip, struct, pickle or torch)
        raise CheckpointError(f"checkpoint {path} is damaged ({one_line(e, 160)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an sgpo-diff checkpoint of format {FORMAT}")
    state = decode({k: v for k, v in state.items() if k != "format"})
    for key in required:
        if key not in state:
            raise CheckpointError(f"checkpoint {path} is damaged (no {key!r} entry)")
        if not isinstance(state[key], dict):
            raise CheckpointError(f"checkpoint {path} is damaged (its {key!r} entry is a {type(state[key]).__name__}, "
                                  f"not a mapping)")
    for key in ("epoch", "total_steps"):
        v = state["counters"].get(key)
        if isinstance(v, torch.Tensor) and v.numel() == 1:
            v = v.item()
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise CheckpointError(f"checkpoint {path} is damaged (its counters have no valid {key!r}: {v!r})")
    return state


def _check_crcs(path: Path) -> None:
    """CheckpointError if a member of the zip archive fails its CRC-32 (a flipped byte in the weights: torch.load
    itself does not check), or the archive cannot be read through."""
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except Exception as e:  # noqa: BLE001 (zipfile raises several types on a damaged archive)
        raise CheckpointError(f"checkpoint {path} is damaged ({one_line(e, 160)})") from None
    if bad is not None:
        raise CheckpointError(f"checkpoint {path} is damaged (its member {bad} fails its CRC check)")


def check_matches(state: dict, cfg: TrainConfig, path: Path) -> None:
    """The checkpoint was written by a run of ``cfg``'s update rule and env (CheckpointError if not); checkpoints
    that name neither are checked by the update rule's own load_state_dict."""
    meta = state.get("meta", {})
    for key in ("algo", "env"):
        if key in meta and meta[key] != getattr(cfg, key):
            raise CheckpointError(
                f"checkpoint {path} was written by a {key}={meta[key]!r} run, but the run's config.yaml says "
                f"{key}={getattr(cfg, key)!r}; the checkpoint does not belong to this run directory")
    envs = state.get("collector", {}).get("c_step") if isinstance(state.get("collector"), dict) else None
    if envs is not None and len(envs) != cfg.num_envs:
        raise CheckpointError(f"checkpoint {path} holds the state of {len(envs)} envs, but the run's config.yaml says "
                              f"num_envs: {cfg.num_envs}; a run resumes with the envs it started with: set num_envs: "
                              f"{len(envs)} in that config.yaml")
    guarded = ("lookahead" in state["algo"]) if "algo" in state else (state.get("corrector", {}).get("kind") == "safeguard")
    if cfg.algo in ("sgpo", "sl") and not guarded:
        raise CheckpointError(f"checkpoint {path} holds no look-ahead networks, so it was not written by an SGPO "
                              f"or SL run, but the run's config.yaml says algo={cfg.algo!r}")


def epoch_files(ckpt_dir: Path) -> list[Path]:
    """The ``epoch_NNNN.pt`` files of a run's checkpoints/ (or actor/) directory, newest first."""
    return sorted(Path(ckpt_dir).glob("epoch_[0-9]*.pt"), reverse=True)


def load_with_fallback(last: Path, warn=print, required: tuple[str, ...] = FULL_KEYS) -> tuple[dict, Path]:
    """``last`` if it loads; else the newest intact ``epoch_NNNN.pt`` beside it (saying so through ``warn``).
    Refusals of unsafe content are never fallen back from: they raise. CheckpointError if none is usable."""
    try:
        return load(last, required=required), Path(last)
    except CheckpointRefused:
        raise
    except CheckpointError as e:
        first = e
    for f in epoch_files(Path(last).parent):
        try:
            state = load(f, required=required)
        except CheckpointError:
            continue
        warn(f"warning: {first}; using {f} (epoch {state['counters']['epoch']}) instead")
        return state, f
    raise CheckpointError(f"{first}; no intact epoch_NNNN.pt beside it to fall back to") from None


def newest_epoch(ckpt_dir: Path) -> int | None:
    """The epoch of the checkpoint a resume would take from ``ckpt_dir``: ``last.pt`` if it loads, else the newest
    ``epoch_NNNN.pt`` that loads (None if none does)."""
    for f in [Path(ckpt_dir) / "last.pt", *epoch_files(Path(ckpt_dir))]:
        epoch = checkpoint_epoch(f)
        if epoch is not None:
            return epoch
    return None


def checkpoint_epoch(path: Path) -> int | None:
    """The epoch a checkpoint holds (None if it is missing or unusable); reads lazily (mmap)."""
    try:
        return int(load(path, mmap=True)["counters"]["epoch"])
    except (CheckpointError, KeyError, TypeError, ValueError):
        return None


def _quote(path: Path) -> str:
    import shlex

    return shlex.quote(str(path))


def convert(path: Path) -> None:
    """Rewrite a checkpoint of the older pickled format in this one (full unpickling: trusted files only)."""
    state = torch.load(path, weights_only=False, map_location="cpu")
    if not isinstance(state, dict) or "policy" not in state:
        raise CheckpointError(f"{path} is not an sgpo-diff checkpoint")
    state.pop("format", None)
    save(Path(path), state)
    load(Path(path))  # the converted file reads with weights_only=True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sgpo_diff.checkpoint", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("convert", help="rewrite checkpoints of the older pickled format (files you trust only)")
    c.add_argument("paths", nargs="+", type=Path, metavar="PATH")
    k = sub.add_parser("check", help="load checkpoints the safe way and print their epoch")
    k.add_argument("paths", nargs="+", type=Path, metavar="PATH")
    a = p.parse_args(argv)
    rc = 0
    for path in a.paths:
        try:
            if a.cmd == "convert":
                convert(path)
                print(f"converted {path}")
            else:
                print(f"{path}: epoch {load(path)['counters']['epoch']}")
        except (CheckpointError, OSError, pickle.UnpicklingError, RuntimeError) as e:
            print(f"error: {e}", file=sys.stderr)
            rc = 2
    return rc


if __name__ == "__main__":
    sys.exit(main())
