"""What a saved run's config needs to read as today's: the keys added since (with the values such runs used), and
the provenance written beside the keys (the version and git commit that wrote a run)."""

from __future__ import annotations

from pathlib import Path

PROVENANCE_KEYS = ("sgpo_diff_version", "git_commit")  # written with a run's config, not config keys


def provenance() -> dict:
    """The package version and, in a git checkout, its commit (+dirty when the work tree has changes)."""
    import subprocess

    from sgpo_diff.version import __version__

    out = {"sgpo_diff_version": __version__, "git_commit": None}
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=5)
        if commit.returncode == 0:
            dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            out["git_commit"] = commit.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return out


# Keys added after runs were first written whose default differs from what those runs did. A saved config.yaml
# holds every key of the version that wrote it, so a missing key means the run predates the key: (key, the
# algorithms it applies to (None: all), the value such runs used).
BEFORE_KEY_EXISTED = (
    ("sg_feasibility", ("sgpo", "sl"), "box"),         # decided feasibility in the action box
    ("lookahead_activation", ("sgpo", "sl"), "tanh"),  # tanh look-ahead networks
    ("terminal_cost", None, "zero"),                   # bootstrapped V_C = 0 after a termination (every algorithm)
    ("rrl_offline_steps", ("rrl",), 0),                # online only, no offline phase
)


def migrate(data: dict) -> dict:
    """A saved run config in today's keys (the one migration step for old runs): every key of
    ``BEFORE_KEY_EXISTED`` that the config lacks gets the value the run used."""
    out = dict(data)
    for key, algos, value in BEFORE_KEY_EXISTED:
        if (algos is None or out.get("algo") in algos) and key not in out:
            out[key] = value
    return out

