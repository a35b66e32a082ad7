"""The sweeps' vocabulary: a figure's curves (:class:`Variant`), the paper's presets, and the names of run folders.

Shared by ``sweep`` (which runs them) and ``report`` (which draws them); it imports neither.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

__all__ = ["EVAL_COLUMNS", "PRESETS", "REAL_EVAL", "Variant", "curves", "env_short", "preset_title"]

REAL_EVAL = {"envs_bullet/JackalNav-v0": "envs_bullet/JackalNavReal-v0"}
EVAL_COLUMNS = ["total_steps", "env", "episodes", "return_mean", "return_std", "cv_mean", "cv_std", "score_mean",
                "score_std", "jc", "jc_limit"]


@dataclass(frozen=True)
class Variant:
    """One curve of a figure: an algorithm and the config overrides that make it (e.g. SGPO with M = {1})."""

    label: str                  # directory name and legend key
    algo: str
    sets: dict = field(default_factory=dict)
    title: str = ""             # legend text (default: the label)

    def __hash__(self) -> int:
        return hash((self.label, self.algo, json.dumps(self.sets, sort_keys=True)))


def _horizons(last: int) -> list[int]:
    return list(range(1, last + 1, 5))


PRESETS: dict[str, dict] = {
    "paper": {  # section V-C, Figure 5 a-e
        "variants": [Variant("sgpo", "sgpo", title="SGPO"), Variant("cpo", "cpo", title="CPO"),
                     Variant("rrl", "rrl", title="RRL"), Variant("ppo", "ppo", title="PPO"),
                     Variant("ppo-lag", "ppo-lag", title="PPO-Lagrangian")],
        "envs": ["PointGoal", "CarGoal", "DoggoGoal", "JackalNav"], "seeds": 5, "total_steps": 1_000_000},
    "ablation-horizon": {  # section V-D, Figure 5 f
        "variants": [Variant(f"sgpo-M{len(_horizons(k))}", "sgpo", {"horizons": _horizons(k)},
                             title="SGPO M={" + (",".join(map(str, _horizons(k))) if k <= 11 else
                                                 f"1,6,...,{k}") + "}")
                     for k in (1, 11, 21, 31, 41)] + [Variant("sl", "sl", title="SL")],
        "envs": ["PointGoal"], "seeds": 5, "total_steps": 1_000_000},
}


def curves(label: str | None = None) -> list[Variant]:
    """Every preset's curves, or those of ``label``."""
    return [v for p in PRESETS.values() for v in p["variants"] if label is None or v.label == label]


def preset_title(label: str) -> str:
    """The legend text the presets give ``label`` (e.g. ppo-lag: PPO-Lagrangian), "" for a label they lack."""
    return next((v.title for v in curves(label) if v.title), "")


def env_short(eid: str) -> str:
    return eid.split("/")[-1].rsplit("-v", 1)[0]
