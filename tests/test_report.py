"""report.py on synthetic run directories: the table values by hand, the plots written."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sgpo_diff.experiments import report
from sgpo_diff.train import COLUMNS

ENV = "envs_bullet/PointGoal-v0"  # max_episode_steps 100 below: CV limit 0.025 * 100 = 2.5


def write_run(d: Path, algo: str, seed: int, ep_cv, ep_return, cv_per_step, wall=10.0, label=None, env=ENV,
              extra=None, jc=None):
    d.mkdir(parents=True)
    (d / "config.yaml").write_text(f"algo: {algo}\nenv: {env}\nseed: {seed}\nsteps_per_epoch: 1000\n"
                                   "cost_limit_per_step: 0.025\nenv_kwargs: {max_episode_steps: 100}\n")
    if label:
        (d / "sweep.json").write_text(json.dumps({"label": label, "title": label.upper()}))
    with (d / "progress.csv").open("w", newline="") as f:
        extra = extra or {}
        w = csv.DictWriter(f, fieldnames=COLUMNS + list(extra))
        w.writeheader()
        for i, (cv, ret) in enumerate(zip(ep_cv, ep_return)):
            w.writerow({**{c: "nan" for c in COLUMNS}, "total_steps": 1000 * (i + 1), "epoch": i + 1, "ep_cv": cv,
                        "ep_return": ret, "score": ret / (1 + cv) if not math.isnan(cv) else "nan",
                        "cv_per_step": cv_per_step, "wall_time": wall * (i + 1) / len(ep_cv),
                        "jc": jc[i] if jc else "nan", "jc_limit": 2.5,
                        **{k: v[i] for k, v in extra.items()}})


@pytest.fixture
def runs(tmp_path):
    r = tmp_path / "runs"
    write_run(r / "a", "cpo", 0, [10, 4, 2, 3, 1], [1, 2, 3, 4, 5], 0.01, wall=10, jc=[5, 3, 2, 2, 1])
    write_run(r / "b", "cpo", 1, [8, 2, 4, float("nan"), 1], [2, 3, 4, 5, 6], 0.02, wall=20, jc=[4, 3, 3, 2, 2])
    write_run(r / "c", "ppo", 0, [10] * 5, [9] * 5, 0.1, jc=[10] * 5)
    write_run(r / "d", "sgpo", 0, [0] * 5, [3] * 5, 0.0, label="sgpo-M3", jc=[0.5] * 5)
    return r


def test_table_values_by_hand(runs):
    g = report.group(report.load_runs(runs))[ENV]
    assert list(g) == ["cpo", "ppo", "sgpo-M3"]
    cpo = report.summarise(g["cpo"], final_epochs=3)
    # mean CV [9, 3, 3, 3 (seed 1 nan), 1] vs 2.5: stays satisfied from the epoch ending at 5000, i.e. after 4000
    assert cpo["cv_limit"] == pytest.approx(2.5)
    assert cpo["steps_to_constraint"] == 4000
    assert cpo["train_cvs"] == pytest.approx([50, 100])           # 5 epochs x 1000 steps x cv_per_step
    assert cpo["final_return"] == pytest.approx([4, 5])             # mean of the last 3 epochs
    assert cpo["final_cv"] == pytest.approx([2, (2 + 4 + 1) / 3])    # the last 3 epochs with episodes
    assert cpo["final_cv_per_1000"] == pytest.approx([10, 20])      # 1000 x cv_per_step
    # the constraint CPO optimises: mean J_C [4.5, 3, 2.5, 2, 1.5] vs its limit 2.5 holds from the third epoch on
    assert cpo["jc_limit"] == 2.5 and cpo["steps_to_jc_limit"] == 2000
    assert cpo["final_jc"] == pytest.approx([5 / 3, 7 / 3])
    assert cpo["wall_time"] == pytest.approx([10, 20]) and cpo["seeds"] == [0, 1]
    assert math.isnan(report.summarise(g["ppo"])["steps_to_constraint"])
    assert math.isnan(report.summarise(g["ppo"])["steps_to_jc_limit"])
    assert report.summarise(g["sgpo-M3"])["steps_to_constraint"] == 0


def test_mean_curve_and_steps_to_constraint():
    steps = np.array([1000, 2000, 3000, 4000])
    assert report.steps_to_constraint(steps, np.array([1.0, 3.0, 1.0, 2.0]), 2.5, 1000) == 2000
    assert report.steps_to_constraint(steps, np.array([1.0, 1.0, 1.0, 3.0]), 2.5, 1000) != report.steps_to_constraint(
        steps, np.array([1.0, 1.0, 1.0, 1.0]), 2.5, 1000)
    assert math.isnan(report.steps_to_constraint(steps, np.array([1.0, 1.0, 1.0, 3.0]), 2.5, 1000))


def test_report_writes_the_markdown_and_the_plots(runs, tmp_path, capsys):
    out = tmp_path / "out"
    assert report.main([str(runs), "--out", str(out)]) == 0
    md = (out / "results.md").read_text()
    assert "J_C limit: 2.5;" in md
    assert "| CPO | 4,000 | 2,000 | 75 ± 25 | 4.50 ± 0.50 | 1.550 ± 0.050 | 2.2 ± 0.2 | 15.0 ± 5.0 | 2.00 ± 0.33 |" in md
    assert "| PPO | not reached | not reached | 500 | 9.00 |" in md
    assert "| SGPO M={1,6,11} | 0 | 0 |" in md and "![PointGoal-v0](PointGoal-v0.png)" in md
    with Image.open(out / "PointGoal-v0.png") as im:
        assert im.size[0] > 200 and im.size[1] > 200
    assert (out / "PointGoal-v0.png").stat().st_size < 150_000
    assert "results.md" in capsys.readouterr().out


def test_colours_follow_the_paper():
    c = report.colours(["sgpo", "cpo", "rrl", "ppo", "sl"])
    assert c["sgpo"] == "tab:blue" and c["cpo"] == "tab:orange" and c["rrl"] == "tab:green" and c["ppo"] == "tab:red"
    assert c["sl"] not in {"tab:blue", "tab:orange", "tab:green", "tab:red"}


def test_real_env_evaluations_get_their_own_table_and_plot(runs, tmp_path):
    cols = ["total_steps", "env", "episodes", "return_mean", "return_std", "cv_mean", "cv_std", "score_mean",
            "score_std"]
    with (runs / "a" / "eval_real.csv").open("w", newline="") as f:  # a file from before evaluations had J_C
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerow({"total_steps": 4000, "env": "envs_bullet/JackalNavReal-v0", "episodes": 10, "return_mean": 2,
                    "return_std": 0, "cv_mean": 1, "cv_std": 0, "score_mean": 1, "score_std": 0})
    out = tmp_path / "out"
    written = report.report(runs, out)
    assert (out / "PointGoal-v0_real.png").exists() and "PointGoal-v0_real" in written
    assert "| CPO | 4,000 | envs_bullet/JackalNavReal-v0 | 2.00 | 1.0 | n/a | 1.000 | 1 |" in (out / "results.md").read_text()
    from sgpo_diff.experiments.sweep import append_eval  # a later row: the header widens, J_C is shown

    append_eval(runs / "a", {"total_steps": 8000, "env": "envs_bullet/JackalNavReal-v0", "episodes": 10,
                             "return_mean": 3, "return_std": 0, "cv_mean": 2, "cv_std": 0, "score_mean": 1.5,
                             "score_std": 0, "jc": 1.25, "jc_limit": 2.5})
    md = report.real_table("J", report.group(report.load_runs(runs))[ENV])
    assert "| CPO | 4,000 | envs_bullet/JackalNavReal-v0 | 2.00 | 1.0 | n/a | 1.000 | 1 |" in md
    assert "| CPO | 8,000 | envs_bullet/JackalNavReal-v0 | 3.00 | 2.0 | 1.25 (D 2.50) | 1.500 | 1 |" in md


def test_no_runs_is_a_clear_error(tmp_path, capsys):
    assert report.main([str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no run directories" in capsys.readouterr().err


def test_several_envs_also_get_a_side_by_side_figure(runs, tmp_path):
    write_run(runs / "e", "cpo", 0, [1] * 3, [1] * 3, 0.0, env="envs_bullet/CarGoal-v0")
    written = report.report(runs, tmp_path / "out")
    assert {"PointGoal-v0", "CarGoal-v0", "all_envs"} <= set(written)
    assert list(report.group(report.load_runs(runs))) == ["envs_bullet/PointGoal-v0", "envs_bullet/CarGoal-v0"]
    with Image.open(written["all_envs"]) as im:
        assert im.size[0] > 1.5 * im.size[1]  # two columns
    assert not (tmp_path / "out" / "figure5.png").exists()  # that name is the Figure 5 layout's (--figure5)


def test_cv_sources_table_weights_epochs_by_their_cv_steps(runs, tmp_path):
    """Shares over all CV steps: epoch 1 has 30 CV steps, 20 % with every row kept; epoch 2 has 10, 100 %."""
    cols = {"cv_steps": [30, 10], "cv_all_kept": [0.2, 1.0], "cv_some_dropped": [0.3, 0.0],
            "cv_all_dropped": [0.5, 0.0], "cv_clipped": [0.4, 0.0], "cv_pred_cost": [-0.1, -0.2],
            "cv_real_cost": [0.05, 0.01], "cv_entries": [0.1, 0.5], "cv_entry_clipped": [1.0, 0.0]}
    write_run(runs / "f", "sgpo", 1, [1, 1], [1, 1], 0.02, wall=5, extra=cols)
    md = report.cv_sources_table(ENV, report.group(report.load_runs(runs))[ENV])
    # entries: 3 of epoch 1's CV steps (all clipped) and 5 of epoch 2's (none): 8 of 40, 3 of 8 clipped
    assert "| SGPO | 40 | 40.0% | 22.5% | 37.5% | 30.0% | -0.125 | +0.040 | 20.0% | 37.5% |" in md
    table = report.results_table(ENV, report.group(report.load_runs(runs))[ENV])
    # wall time per env step: CPO (10 + 20) / 2 / 5000; SGPO 5 / 2000 -> 0.83
    assert "| 15 | 1.00 | 2 |" in table and "| 5 | 0.83 | 1 |" in table


def test_evaluation_csvs_get_a_table_per_env(runs, tmp_path):
    from sgpo_diff.evaluate import append_csv

    base = {"env": ENV, "episodes": 30, "deterministic": False}
    for seed, (ret, cv) in enumerate([(2.0, 1.0), (4.0, 3.0)]):
        append_csv(tmp_path / "sgpo.csv", {**base, "run_dir": f"r{seed}", "safeguard": True, "lookahead": "learned",
                                           "feasibility": "rows", "return_mean": ret, "cv_mean": cv, "score_mean": 1.0})
        append_csv(tmp_path / "sgpo.csv", {**base, "run_dir": f"r{seed}", "safeguard": False, "return_mean": ret,
                                           "cv_mean": 10 * cv, "score_mean": 0.5})
    out = tmp_path / "out"
    assert report.main([str(runs), "--out", str(out), "--evaluations", str(tmp_path / "sgpo.csv")]) == 0
    md = (out / "results.md").read_text()
    assert "test-time evaluations" in md
    assert "| sgpo | learned rows, rows | 2 | 30 | 3.00 ± 1.00 | 2.0 ± 1.0 | 1.000 ± 0.000 |" in md
    assert "| sgpo | no safeguard | 2 | 30 | 3.00 ± 1.00 | 20.0 ± 10.0 | 0.500 ± 0.000 |" in md
    assert report.main([str(runs), "--out", str(out), "--evaluations", str(tmp_path / "nope.csv")]) == 2


def test_figure5_layout_has_a_panel_per_paper_panel_and_lists_what_is_missing(runs, tmp_path, capsys):
    """The fixture's PointGoal runs at 5,000 steps: panel a has CPO (2 seeds), PPO and no SGPO label ("sgpo-M3"
    belongs to the ablation, panel f); every panel is short of its budget; RRL's offline phase gets a column."""
    write_run(runs / "r", "rrl", 0, [5] * 5, [1] * 5, 0.01, label="rrl")
    (runs / "r" / "offline.csv").write_text("offline_steps,offline_cv,offline_episodes,offline_qrisk_loss,"
                                            "offline_s\n150000,7000,144,0.03,70\n")
    out = tmp_path / "f5"
    assert report.main([str(runs), "--out", str(out), "--figure5"]) == 0
    md = (out / "results.md").read_text()
    assert (out / "fig5a_PointGoal.png").exists() and (out / "figure5.png").exists()
    assert (out / "fig5f_PointGoal_ablation.png").exists() and not (out / "fig5b_CarGoal.png").exists()
    a = md[md.index("### (a) PointGoal"):md.index("### (b)")]
    assert "| CPO |" in a and "| PPO |" in a and "SGPO M={1,6,11}" not in a
    assert "| RRL |" in a and "150,000 (7,000) |" in a and "offline steps (CVs)" in a
    f = md[md.index("### (f)"):md.index("## Still missing")]
    assert "SGPO M={1,6,11}" in f and "| CPO |" not in f
    assert "### (b) CarGoal\n\nNo runs yet." in md
    missing = md[md.index("## Still missing"):]
    assert "- (a) PointGoal sgpo: no run for seeds 0, 1, 2, 3, 4" in missing
    assert "- (a) PointGoal cpo: no run for seeds 2, 3, 4; s0 at 5,000; s1 at 5,000" in missing
    assert "- (f) PointGoal sgpo-M3: no run for seeds 1, 2, 3, 4; s0 at 5,000" in missing  # 5 seeds, every panel
    assert "- (e) JackalNav sgpo: no run for seeds 0, 1, 2, 3, 4" in missing
    assert report.main([str(runs), "--out", str(out), "--figure5", "--evaluations", "x.csv"]) == 2
    assert "--figure5 takes no --evaluations" in capsys.readouterr().err


def test_figure5_with_every_run_at_budget_says_nothing_is_missing(tmp_path):
    r = tmp_path / "runs"
    for panel in report.FIGURE5:
        if panel.real or panel.env != "PointGoal":
            continue
        for lab in panel.labels:
            for s in range(panel.seeds):
                d = r / panel.key / lab / f"s{s}"
                write_run(d, "sgpo", s, [1.0], [1.0], 0.0, label=lab)
                rows = (d / "progress.csv").read_text().replace("\n1000,", f"\n{panel.total_steps},", 1)
                (d / "progress.csv").write_text(rows)
    report.figure5_report(r, tmp_path / "out")
    md = (tmp_path / "out" / "results.md").read_text()
    missing = md[md.index("## Still missing"):]
    assert "(a)" not in missing and "(f)" not in missing and "- (b) CarGoal sgpo" in missing


def test_an_epoch_without_finished_episodes_is_no_violation(tmp_path):
    """A run with 0 CVs whose first epochs finish no episode meets the constraint from the start (it showed the
    start of the first epoch with an episode)."""
    write_run(tmp_path / "r" / "a", "sgpo", 0, [float("nan"), float("nan"), 0, 0], [0, 0, 1, 1], 0.0)
    write_run(tmp_path / "r" / "b", "cpo", 0, [float("nan"), 30, float("nan"), 1], [0, 0, 1, 1], 0.0)
    g = report.group(report.load_runs(tmp_path / "r"))[ENV]
    assert report.summarise(g["sgpo"])["steps_to_constraint"] == 0
    assert report.summarise(g["cpo"])["steps_to_constraint"] == 2000  # after the violation at epoch 2
    steps = np.array([1000, 2000, 3000])
    assert math.isnan(report.steps_to_constraint(steps, np.array([1.0, 30.0, np.nan]), 2.5, 1000))


def test_variants_are_labelled_by_what_differs_and_figures_are_fit_for_a_paper(tmp_path):
    r = tmp_path / "r"
    write_run(r / "a", "sgpo", 0, [1, 1], [1, 1], 0.0)
    write_run(r / "b", "sgpo", 0, [2, 2], [1, 1], 0.0)
    with (r / "b" / "config.yaml").open("a") as f:
        f.write("sg_fallback: descend\n")
    write_run(r / "c", "sgpo", 0, [3, 3], [1, 1], 0.0)  # the settings of a preset curve: that curve
    with (r / "c" / "config.yaml").open("a") as f:
        f.write("horizons: [1, 6, 11]\n")
    g = report.group(report.load_runs(r))[ENV]
    assert [runs[0].title for runs in g.values()] == ["SGPO", "SGPO (sg_fallback=descend)", "SGPO M={1,6,11}"]
    assert list(g)[2] == "sgpo-M3"
    out = tmp_path / "out"
    assert report.main([str(r), "--out", str(out), "--smooth", "2"]) == 0
    md = (out / "results.md").read_text()
    assert "one fifth of the standard deviation" in md and "smoothed by a trailing mean over 2 epochs" in md
    assert (out / "PointGoal-v0.pdf").exists()
    with Image.open(out / "PointGoal-v0.png") as im:
        assert im.size[0] >= 4.2 * 150 - 2  # 150 dpi
    np.testing.assert_allclose(report.smooth_curve(np.array([1.0, 3.0, np.nan, 5.0]), 2), [1, 2, 3, 5])
    assert report.main([str(r), "--out", str(tmp_path / "default")]) == 0  # smoothed by default, and it says so
    assert (f"smoothed by a trailing mean over {report.SMOOTH_DEFAULT} epochs"
            in (tmp_path / "default" / "results.md").read_text())
    assert report.main([str(r), "--out", str(tmp_path / "raw"), "--smooth", "1"]) == 0
    assert "smoothed" not in (tmp_path / "raw" / "results.md").read_text()
    assert report.caption(g, 1, band=1.0).count("± one standard deviation over seeds") == 1


def test_figures_are_grids_of_three_with_one_legend_below_the_axes_and_the_limit_on_every_panel(runs, tmp_path):
    """Six panels: two rows of three (not one row of six), x in millions of env steps, the CV limit on every
    panel; one legend for the figure (each curve once, and the limit), below every axis (off the data)."""
    g = report.group(report.load_runs(runs))[ENV]
    plt, fig, pairs = report.draw_panels([{"env": ENV, "groups": g, "title": f"({k})"} for k in "abcdef"])
    assert len(pairs) == 6
    rows = {round(ax_s.get_position().y0, 3) for ax_s, _ in pairs}
    cols = {round(ax_s.get_position().x0, 3) for ax_s, _ in pairs}
    assert len(rows) == 2 and len(cols) == 3
    for ax_s, ax_c in pairs:
        assert ax_c.get_xlabel() == "env steps (millions)"
        assert ax_s.get_legend() is None and ax_c.get_legend() is None
        assert "CV limit (2.5/episode)" in [line.get_label() for line in ax_c.get_lines()]
        assert max(ax_c.get_lines()[0].get_xdata()) == pytest.approx(0.005)  # 5,000 steps
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["CPO", "PPO", "SGPO M={1,6,11}", "CV limit (2.5/episode)"]
    fig.canvas.draw()
    top = legend.get_window_extent().y1
    assert all(top <= ax.get_window_extent().y0 + 1 for pair in pairs for ax in pair)
    plt.close(fig)
    written = report.figure5_report(runs, tmp_path / "f5")
    assert Path(written["figure5_std"]).exists() and "figure5_std.png" in (tmp_path / "f5" / "results.md").read_text()
    assert [p.title for p in report.FIGURE5 if p.key == "e"] == ["(e) JackalNavReal"]
    assert "ppo-lag" in report.PAPER_LABELS
    with Image.open(tmp_path / "f5" / "figure5.png") as im:  # panels a and f: one row
        w, h = im.size
    assert w < 2.2 * h and (tmp_path / "f5" / "figure5.pdf").exists()


def test_several_runs_dirs_read_as_one_and_a_seed_counts_once(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_run(a / "cpo0", "cpo", 0, [1, 1], [1, 2], 0.0)
    write_run(b / "cpo1", "cpo", 1, [3, 3], [3, 4], 0.0)
    write_run(b / "ppo0", "ppo", 0, [5, 5], [5, 6], 0.0)
    g = report.group(report.load_runs([a, b, a]))[ENV]  # a directory given twice: its runs once
    assert list(g) == ["cpo", "ppo"] and [r.seed for r in g["cpo"]] == [0, 1]
    out = tmp_path / "out"
    assert report.main([str(a), str(b), "--out", str(out)]) == 0
    assert "| CPO |" in (out / "results.md").read_text() and "| PPO |" in (out / "results.md").read_text()
    write_run(b / "again", "cpo", 0, [2, 2], [1, 1], 0.0)  # seed 0 of CPO in both directories
    with pytest.raises(ValueError, match="two runs of cpo .* with seed 0"):
        report.load_runs([a, b])
    assert report.main([str(a), str(tmp_path / "none"), "--out", str(out)]) == 2


def test_figure5_panel_f_shows_the_default_sgpo_as_its_default_horizons(tmp_path):
    """SGPO's default M on PointGoal, {1, 6, ..., 41} (configs/sgpo.yaml): panel f takes panel a's SGPO runs for it,
    unless it has its own."""
    r = tmp_path / "runs"
    write_run(r / "sgpo0", "sgpo", 0, [1, 1], [2, 2], 0.0)
    write_run(r / "m1", "sgpo", 0, [4, 4], [2, 2], 0.0, label="sgpo-M1")
    groups = report.group(report.load_runs(r))
    f = next(p for p in report.FIGURE5 if p.key == "f")
    g = report.panel_groups(f, groups)
    assert list(g) == ["sgpo-M1", "sgpo-M9"] and g["sgpo-M9"][0].title == "SGPO M={1,6,...,41}"
    assert g["sgpo-M9"][0].run_dir == r / "sgpo0" and groups[ENV]["sgpo"][0].title == "SGPO"  # a copy, retitled
    missing = "\n".join(report.missing_runs(f, groups))
    assert "sgpo-M9: no run for seeds 1, 2, 3, 4" in missing and "sgpo-M9: no run for seeds 0" not in missing
    write_run(r / "m5", "sgpo", 0, [9, 9], [2, 2], 0.0, label="sgpo-M9")  # its own runs come first
    assert report.panel_groups(f, report.group(report.load_runs(r)))["sgpo-M9"][0].run_dir == r / "m5"


def test_duplicates_keep_the_newest_or_the_longest_run_and_say_so(tmp_path):
    """Two runs of CPO with seed 0 (an exploratory runs/ folder): an error that names --duplicates, or one kept."""
    import os

    r = tmp_path / "runs"
    write_run(r / "long_old", "cpo", 0, [1, 1, 1], [1, 1, 1], 0.0)
    write_run(r / "short_new", "cpo", 0, [5, 5], [2, 2], 0.0)
    write_run(r / "other_seed", "cpo", 1, [3, 3], [3, 3], 0.0)
    os.utime(r / "long_old" / "progress.csv", (1e9, 1e9))  # written long ago
    with pytest.raises(ValueError, match="keep one with --duplicates newest|longest"):
        report.load_runs(r)
    newest = {x.run_dir.name for x in report.load_runs(r, "newest")}
    longest = {x.run_dir.name for x in report.load_runs(r, "longest")}
    assert newest == {"short_new", "other_seed"} and longest == {"long_old", "other_seed"}
    out = tmp_path / "out"
    assert report.main([str(r), "--out", str(out), "--duplicates", "longest"]) == 0
    md = (out / "results.md").read_text()
    assert "left out, keeping the longest one" in md and f"- {r / 'short_new'} (kept {r / 'long_old'})" in md
    assert "| 2,000/3,000 |" in md  # env steps: seed 1's run and the kept (longer) seed-0 run
    with pytest.raises(ValueError, match="unknown duplicates rule"):
        report.choose_duplicates([], "oldest")


def test_a_run_without_a_time_limit_is_reported_per_1000_steps(tmp_path):
    """An env with no max_episode_steps has no CV limit per episode: the table says so, gives CVs per 1000 steps
    and J_C, and the plot draws CVs per 1000 steps with no limit line."""
    import gymnasium as gym

    if "NoTimeLimitLine-v0" not in gym.registry:
        gym.register(id="NoTimeLimitLine-v0", entry_point="line_env:make_line_world")  # no max_episode_steps
    r = tmp_path / "runs"
    write_run(r / "a", "cpo", 0, [float("nan")] * 3, [1, 2, 3], 0.004, env="NoTimeLimitLine-v0", jc=[3, 2, 1])
    cfg = (r / "a" / "config.yaml").read_text().replace("env_kwargs: {max_episode_steps: 100}\n", "")
    (r / "a" / "config.yaml").write_text(cfg)
    runs = report.load_runs(r)
    assert len(runs) == 1 and math.isnan(runs[0].cv_limit)
    out = tmp_path / "out"
    written = report.report(r, out)
    md = (out / "results.md").read_text()
    assert "CV limit per episode: none (the env has no time limit; compare CVs per 1000 steps and J_C)" in md
    row = next(line for line in md.splitlines() if line.startswith("| CPO |"))
    assert row.split(" | ")[1] == "n/a (no time limit)" and " | 4.0 | " in row  # 1000 x 0.004 CVs per 1000 steps
    assert "CVs per 1000 steps, with no limit line" in md
    assert Path(written["NoTimeLimitLine-v0"]).is_file()


@pytest.mark.parametrize("env,name", [("pointdisc:PointDisc-v0", "pointdisc_PointDisc-v0"),
                                      ("envs_bullet/PointGoal-v0", "PointGoal-v0"),
                                      ("my mod:Weird Env/..", "env"), ("a:b?c*d<e>|f", "a_b_c_d_e_f")])
def test_figure_file_names_are_safe(env, name):
    assert report.file_name(env) == name


def test_a_module_env_gets_a_safe_figure_name_and_link(tmp_path):
    """A ``module:Id`` env: the PNG is named without the colon, and results.md links to that name."""
    r = tmp_path / "runs"
    write_run(r / "a", "cpo", 0, [1, 1], [1, 2], 0.0, env="line_env:LineWorld-v0")
    written = report.report(r, tmp_path / "out")
    png = Path(written["line_env_LineWorld-v0"])
    assert png.is_file() and ":" not in png.name
    assert f"]({png.name})" in (tmp_path / "out" / "results.md").read_text()


def test_a_run_without_a_title_gets_its_presets_title(tmp_path):
    """PPO-Lagrangian runs of a sweep.json without a title (or with no sweep.json) read as the preset's curve."""
    r = tmp_path / "r"
    write_run(r / "a", "ppo-lag", 0, [1, 1], [1, 1], 0.0)
    write_run(r / "b", "ppo", 0, [1, 1], [1, 1], 0.0)
    (r / "a" / "sweep.json").write_text(json.dumps({"label": "ppo-lag", "title": ""}))
    write_run(r / "c", "sgpo", 0, [1, 1], [1, 1], 0.0, label="sgpo")
    (r / "c" / "sweep.json").write_text(json.dumps({"label": "sgpo", "title": "SGPO, ours"}))  # a title of its own
    g = report.group(report.load_runs(r))[ENV]
    assert {lab: runs[0].title for lab, runs in g.items()} == {"ppo-lag": "PPO-Lagrangian", "ppo": "PPO",
                                                               "sgpo": "SGPO, ours"}
    (r / "a" / "sweep.json").write_text(json.dumps({"label": "ppo-lag", "title": "PPO-LAG"}))  # the sweep's default
    assert report.group(report.load_runs(r))[ENV]["ppo-lag"][0].title == "PPO-Lagrangian"


def test_the_same_runs_give_the_same_files_byte_for_byte(runs, tmp_path):
    import time

    report.report(runs, tmp_path / "one")
    time.sleep(1.1)  # a timestamp in a file would now differ
    report.report(runs, tmp_path / "two")
    names = sorted(p.name for p in (tmp_path / "one").iterdir())
    assert "PointGoal-v0.pdf" in names and names == sorted(p.name for p in (tmp_path / "two").iterdir())
    for name in names:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name


def test_the_legend_of_a_one_panel_figure_fits_inside_it(tmp_path):
    r = tmp_path / "r"
    for k, m in enumerate(["[1]", "[1, 6, 11]", "[1, 6, 11, 16, 21]", "[1, 6, 11, 16, 21, 26, 31]"]):
        write_run(r / f"m{k}", "sgpo", 0, [1, 1], [1, 1], 0.0)
        with (r / f"m{k}" / "config.yaml").open("a") as f:
            f.write(f"horizons: {m}\n")
    write_run(r / "sl", "sl", 0, [1, 1], [1, 1], 0.0)
    g = report.group(report.load_runs(r))[ENV]
    plt, fig, _ = report.draw_panels([{"env": ENV, "groups": g, "title": "(f)"}])
    fig.canvas.draw()
    (legend,) = fig.legends
    box, page = legend.get_window_extent(), fig.bbox
    assert page.x0 <= box.x0 and box.x1 <= page.x1 and page.y0 <= box.y0, (box, page)
    plt.close(fig)


def test_the_cv_band_stops_at_zero_and_the_score_band_does_not(tmp_path):
    """One standard deviation around a small mean CV would reach below 0: the band stops there (no run has fewer
    than 0 CVs); the score band, which can be negative, is not cut."""
    r = tmp_path / "r"
    write_run(r / "a", "cpo", 0, [0, 0, 0], [-3, -3, -3], 0.0)
    write_run(r / "b", "cpo", 1, [0, 0, 0], [-3, -3, -3], 0.0)
    write_run(r / "c", "cpo", 2, [9, 9, 9], [3, 3, 3], 0.0)  # CVs: mean 3, std 4.24
    g = report.group(report.load_runs(r))[ENV]
    plt, fig, pairs = report.draw_panels([{"env": ENV, "groups": g}], smooth=1, band=1.0)
    ((ax_s, ax_c),) = pairs
    (cv_band,), (score_band,) = ax_c.collections, ax_s.collections
    assert cv_band.get_paths()[0].vertices[:, 1].min() == 0.0
    assert score_band.get_paths()[0].vertices[:, 1].min() < -1.0
    plt.close(fig)
