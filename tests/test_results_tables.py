"""The committed results tables say what their committed run data say: for every results folder, each table row's
training CVs, steps to the constraint and final score are recomputed from the committed progress.csv files
(``sgpo_diff.experiments.report``) and must be found, the same, in the committed results.md."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pytest

from sgpo_diff.experiments import report

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
# results folder -> the run directories its results.md was made from (its README's remake command); figure5's
# tables are the report's Figure 5 layout (``report --figure5``: one table per panel)
FOLDERS = {
    "figure5": ["figure5/runs"],
    "safety_gymnasium": ["safety_gymnasium/runs"],
    "safeguard_design": ["safeguard_design/runs"],
    "earlier/paper_horizons": ["earlier/paper_horizons/runs"],
    "earlier/safety_gymnasium_k10": ["earlier/safety_gymnasium_k10/runs"],
}
KEYS = ("steps to constraint", "training CVs", "final score")


def table_rows(markdown: str) -> list[dict[str, str]]:
    """Every row of every Markdown table in ``markdown`` as {header: cell}."""
    rows, header = [], None
    for line in markdown.splitlines():
        if not line.startswith("|"):
            header = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header = cells
        elif not all(set(c) <= set("-:") for c in cells):
            rows.append(dict(zip(header, cells)))
    return rows


def key_values(rows: list[dict[str, str]]) -> list[tuple[str, ...]]:
    return sorted(tuple(r[k] for k in KEYS) for r in rows if all(k in r for k in KEYS))


def test_table_rows_are_read_by_header():
    md = "| a | b |\n|---|---:|\n| x | 1 |\n| y | 2 |\n\ntext\n| a | c |\n|---|---|\n| z | 3 |\n"
    assert table_rows(md) == [{"a": "x", "b": "1"}, {"a": "y", "b": "2"}, {"a": "z", "c": "3"}]


@pytest.mark.parametrize("folder", sorted(FOLDERS))
def test_every_table_row_is_recomputed_from_the_committed_runs(folder):
    with contextlib.redirect_stderr(io.StringIO()):
        runs = report.load_runs([RESULTS / d for d in FOLDERS[folder]])
    groups = report.group(runs)
    if folder == "figure5":
        tables = [report.results_table(p.title, report.panel_groups(p, groups), 3) for p in report.FIGURE5
                  if not p.real and report.panel_groups(p, groups)]
    else:
        tables = [report.results_table(env, g, 3) for env, g in groups.items()]
    recomputed = key_values([r for t in tables for r in table_rows(t)])
    committed = key_values(table_rows((RESULTS / folder / "results.md").read_text()))
    assert recomputed and committed == recomputed, (folder, committed, recomputed)


def test_the_check_fails_on_a_changed_number(tmp_path):
    """A table whose training CVs differ by one is caught."""
    md = (RESULTS / "figure5" / "results.md").read_text()
    rows = key_values(table_rows(md))
    cvs = rows[0][1]
    changed = md.replace(f"| {cvs} |", f"| {cvs}0 |", 1)
    assert key_values(table_rows(changed)) != rows


# a README's per-seed tables ("| SGPO seed 0 | training CVs | epochs within the CV limit | final return | ...")
PER_SEED = {"safety_gymnasium": ["safety_gymnasium/runs"]}
NAMES = {"SGPO": "sgpo", "CPO": "cpo", "PPO": "ppo", "PPO-Lagrangian": "ppo-lag", "RRL": "rrl"}
SEED_ROW = re.compile(r"^(?P<name>.+) seed (?P<seed>\d+)$")


def per_seed_cells(run: report.Run) -> dict[str, str]:
    """A run's cells in a README's per-seed table, formatted as those tables write them."""
    s = report.summarise([run])
    cv = run.col("ep_cv")
    return {"training CVs": f"{s['train_cvs'][0]:,.0f}",
            "epochs within the CV limit": f"{int(np.sum(cv <= run.cv_limit))} of {len(cv)}",
            "final return": f"{s['final_return'][0]:.2f}", "final CV/episode": f"{s['final_cv'][0]:.1f}",
            "final J_C": f"{s['final_jc'][0]:.2f}", "final score": f"{s['final_score'][0]:.2f}"}


def per_seed_rows(markdown: str) -> list[tuple[str, int, dict[str, str]]]:
    out = []
    for row in table_rows(markdown):
        m = SEED_ROW.match(row.get("run", ""))
        if m and "training CVs" in row:
            out.append((NAMES[m["name"]], int(m["seed"]), {k: v for k, v in row.items() if k != "run"}))
    return out


@pytest.mark.parametrize("folder", sorted(PER_SEED))
def test_every_per_seed_row_of_a_readme_is_one_committed_runs(folder):
    """Each per-seed row is the run of its algorithm and seed on one of the folder's tasks, cell for cell."""
    with contextlib.redirect_stderr(io.StringIO()):
        runs = report.load_runs([RESULTS / d for d in PER_SEED[folder]])
    rows = per_seed_rows((RESULTS / folder / "README.md").read_text())
    assert rows
    for label, seed, cells in rows:
        candidates = [per_seed_cells(r) for r in runs if r.label == label and r.seed == seed]
        assert any(all(c[k] == v for k, v in cells.items()) for c in candidates), (label, seed, cells, candidates)


def test_the_per_seed_check_fails_on_a_changed_cell():
    md = (RESULTS / "safety_gymnasium" / "README.md").read_text()
    label, seed, cells = per_seed_rows(md)[0]
    changed = md.replace(f"| {cells['final score']} |", f"| {cells['final score']}1 |", 1)
    assert per_seed_rows(changed)[0][2] != cells


def _versus_ppo_lag_rows(markdown: str) -> list[dict[str, str]]:
    return [r for r in table_rows(markdown) if "SGPO's training CVs / PPO-Lagrangian's" in r]


def test_figure5s_sgpo_against_ppo_lagrangian_table_is_its_panels_means():
    """The table of SGPO against PPO-Lagrangian (figure5/README.md): per task, the two training-CV means, their
    ratio and the two final returns are those of the task's panel."""
    with contextlib.redirect_stderr(io.StringIO()):
        groups = report.group(report.load_runs([RESULTS / "figure5" / "runs"]))
    rows = _versus_ppo_lag_rows((RESULTS / "figure5" / "README.md").read_text())
    assert {r["task"] for r in rows} >= {"PointGoal", "CarGoal", "DoggoGoal"}
    for row in rows:
        panel = next(p for p in report.FIGURE5 if p.env == row["task"] and not p.real)
        runs = report.panel_groups(panel, groups)
        sg, pl = report.summarise(runs["sgpo"]), report.summarise(runs["ppo-lag"])
        a, b = float(np.mean(sg["train_cvs"])), float(np.mean(pl["train_cvs"]))
        ratio = f"1/{b / a:.1f}" if a <= b else f"{a / b:.2f}"
        assert row["SGPO's training CVs / PPO-Lagrangian's"] == f"{a:,.0f} / {b:,.0f} = {ratio}", row
        assert row["SGPO's final return"] == report._ms(sg["final_return"], ".2f"), row
        assert row["PPO-Lagrangian's"] == report._ms(pl["final_return"], ".2f"), row
