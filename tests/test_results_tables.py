"""The committed results tables say what their committed run data say: for every results folder, each table row's
training CVs, steps to the constraint and final score are recomputed from the committed progress.csv files
(``sgpo_diff.experiments.report``) and must be found, the same, in the committed results.md."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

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
