"""sweep.py: presets, specs and errors; two tiny runs on the local backend and on Ray started in the test; resume
skips finished runs and continues partial ones; the JackalNav chunks with real-env evaluations."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from sgpo_diff import config as cfgmod
from sgpo_diff import rundir
from sgpo_diff.experiments import sweep

TINY = ["--set", "steps_per_epoch=200", "--set", "num_envs=2", "--set", "tensorboard=false",
        "--set", "env_kwargs={max_episode_steps: 50}", "--seeds", "1"]


def rows(run_dir: Path) -> list[dict]:
    with (run_dir / "progress.csv").open() as f:
        return list(csv.DictReader(f))


def test_presets_name_the_paper_comparison_and_the_horizon_ablation():
    paper = sweep.PRESETS["paper"]
    assert [v.algo for v in paper["variants"]] == ["sgpo", "cpo", "rrl", "ppo", "ppo-lag"]
    assert paper["envs"] == ["PointGoal", "CarGoal", "DoggoGoal", "JackalNav"] and paper["seeds"] == 5
    abl = sweep.PRESETS["ablation-horizon"]["variants"]
    assert [v.sets.get("horizons") for v in abl] == [[1], [1, 6, 11], [1, 6, 11, 16, 21], list(range(1, 32, 5)),
                                                     list(range(1, 42, 5)), None]
    assert [v.algo for v in abl] == ["sgpo"] * 5 + ["sl"]
    assert len({v.label for v in abl}) == 6


def test_env_names_and_errors(tmp_path, capsys):
    assert sweep.env_id("CarGoal") == "envs_bullet/CarGoal-v0"
    assert sweep.env_id("envs_bullet/JackalNav-v0") == "envs_bullet/JackalNav-v0"
    assert sweep.main(["--algos", "ppo,nope", "--envs", "PointGoal", "--out", str(tmp_path)]) == 2
    assert "unknown algorithm 'nope'" in capsys.readouterr().err
    assert sweep.main(["--algos", "ppo", "--envs", "PointGoal", "--set", "seed=3", "--out", str(tmp_path)]) == 2
    assert "chosen by the sweep" in capsys.readouterr().err
    assert sweep.main(["--algos", "ppo", "--envs", "NoSuchEnv", "--out", str(tmp_path)]) == 2
    assert sweep.main(["--algos", "ppo", "--envs", "PointGoal", "--set", "ppo_epochz=3", "--out", str(tmp_path)]) == 2


def test_dry_run_lists_every_run_of_a_preset(tmp_path, capsys):
    assert sweep.main(["--preset", "ablation-horizon", "--seeds", "2", "--out", str(tmp_path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "12 runs" in out and "PointGoal/sgpo-M9/s1" in out and "PointGoal/sl/s0" in out
    assert not any(tmp_path.iterdir())
    # --algos picks a preset's variants by their labels (with their settings), beside plain algorithm names
    assert sweep.main(["--preset", "ablation-horizon", "--algos", "sgpo-M9,sl,ppo", "--seeds", "1", "--out",
                       str(tmp_path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "3 runs" in out and "PointGoal/sgpo-M9/s0" in out and "PointGoal/sl/s0" in out and "PointGoal/ppo/s0" in out
    a = sweep.parse_args(["--preset", "ablation-horizon", "--algos", "sgpo-M3", "--out", str(tmp_path)])
    (spec,) = sweep.specs_from_args(a)[:1]
    assert spec.sets["horizons"] == [1, 6, 11]
    assert sweep.main(["--preset", "ablation-horizon", "--algos", "sgpo-M4", "--out", str(tmp_path), "--dry-run"]) == 2
    assert "unknown algorithm 'sgpo-M4'; choose from sgpo-M1, sgpo-M3" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_local_sweep_runs_skips_finished_and_resumes_partial(tmp_path, capsys):
    args = ["--algos", "ppo,cpo", "--envs", "PointGoal", "--out", str(tmp_path), "--jobs", "2", *TINY]
    assert sweep.main(args + ["--total-steps", "400"]) == 0
    runs = [tmp_path / "PointGoal" / a / "s0" for a in ("ppo", "cpo")]
    for d in runs:
        assert [r["total_steps"] for r in rows(d)] == ["200", "400"]
        spec = json.loads((d / "sweep.json").read_text())
        assert spec["algo"] == d.parent.name and spec["seed"] == 0
        assert (tmp_path / "logs" / f"PointGoal_{d.parent.name}_s0.log").exists()
    first = {d: rows(d) for d in runs}
    capsys.readouterr()
    assert sweep.main(args + ["--total-steps", "400"]) == 0  # nothing to do
    assert "2 finished (skipped), 0 to resume, 0 to start" in capsys.readouterr().out
    assert all(rows(d) == first[d] for d in runs)
    assert sweep.main(args + ["--total-steps", "600"]) == 0  # longer budget: both resumed
    assert "2 to resume" in capsys.readouterr().out
    for d in runs:
        r = rows(d)
        assert [x["total_steps"] for x in r] == ["200", "400", "600"] and r[:2] == first[d]
    # a different config in the same directories is refused
    assert sweep.main(args + ["--total-steps", "600", "--set", "pi_lr=0.001"]) == 2
    # the report of the partial sweep: panel a so far, and what it still lacks against Figure 5's budget
    assert sweep.main(args + ["--total-steps", "600", "--dry-run", "--report", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "results.md").read_text()
    assert "| PPO |" in md and "| CPO |" in md and (tmp_path / "rep" / "fig5a_PointGoal.png").exists()
    assert "- (a) PointGoal ppo: no run for seeds 1, 2, 3, 4; s0 at 600" in md
    assert "- (a) PointGoal sgpo: no run for seeds 0, 1, 2, 3, 4" in md


def test_a_run_that_died_before_its_first_checkpoint_is_started_again(tmp_path):
    spec = sweep.build_specs(tmp_path, [sweep.Variant("ppo", "ppo")], ["PointGoal"], [0], 200,
                             {"steps_per_epoch": 200, "num_envs": 2, "tensorboard": False,
                              "env_kwargs": {"max_episode_steps": 50}})[0]
    d = Path(spec.run_dir)
    rundir.mark_run(d)  # the marker is written first, so a crash in the first epoch leaves it
    (d / "config.yaml").write_text("algo: ppo\n")
    (d / "notes.txt").write_text("mine")
    assert sweep.run_status(spec) == "new"
    assert sweep.run_one(spec)["was"] == "new"
    assert sweep.run_status(spec) == "done" and len(rows(d)) == 1
    assert (d / "notes.txt").read_text() == "mine"  # restarting overwrites the run's own files, deletes nothing else


def test_a_folder_without_the_run_marker_is_never_cleared_by_train_or_the_sweep(tmp_path, capsys):
    """A non-empty folder that is not a run (no marker), named as a run: refused with one line before anything is
    written, and every file in it kept, whether train or the sweep is pointed at it."""
    from sgpo_diff import train as trainmod

    thesis = tmp_path / "thesis"
    (thesis / "tb").mkdir(parents=True)
    (thesis / "tb" / "data.txt").write_text("x")
    (thesis / "progress.csv").write_text("my,data\n")
    before = sorted((p.relative_to(thesis), p.read_bytes() if p.is_file() else b"") for p in thesis.rglob("*"))
    assert trainmod.main(["--logdir", str(tmp_path), "--set", "run_name=thesis", "--algo", "ppo", "--set",
                          "tensorboard=false", "--total-steps", "200"]) == 2
    err = capsys.readouterr().err
    assert "not an sgpo-diff run directory" in err and err.count("\n") == 1
    with pytest.raises(cfgmod.ConfigError, match="not an sgpo-diff run directory"):
        trainmod.train(cfgmod.resolve("ppo"), thesis)  # the Python API refuses it too
    spec = sweep.build_specs(tmp_path / "out", [sweep.Variant("ppo", "ppo")], ["PointGoal"], [0], 200, {})[0]
    d = Path(spec.run_dir)
    d.mkdir(parents=True)
    (d / "draft.txt").write_text("keep me")
    with pytest.raises(RuntimeError, match="not an sgpo-diff run directory"):
        sweep.run_one(spec)
    assert (d / "draft.txt").read_text() == "keep me" and not (d / rundir.MARKER_NAME).exists()
    after = sorted((p.relative_to(thesis), p.read_bytes() if p.is_file() else b"") for p in thesis.rglob("*"))
    assert after == before


def test_a_run_whose_last_pt_is_gone_resumes_from_its_newest_epoch_checkpoint(tmp_path, capsys):
    """checkpoint_every=1, then last.pt deleted: the sweep resumes from the newest epoch_NNNN.pt (not a retrain,
    nothing deleted), and --resume takes it too."""
    from sgpo_diff import train as trainmod

    args = ["--algos", "ppo", "--envs", "PointGoal", "--out", str(tmp_path), *TINY, "--set", "checkpoint_every=1"]
    assert sweep.main([*args, "--total-steps", "400"]) == 0
    d = tmp_path / "PointGoal" / "ppo" / "s0"
    assert "starting it again" not in (tmp_path / "logs" / "PointGoal_ppo_s0.log").read_text()  # a fresh start
    (d / "checkpoints" / "last.pt").unlink()
    (d / "notes.txt").write_text("mine")
    spec = sweep.specs_from_args(sweep.parse_args([*args, "--total-steps", "600"]))[0]
    assert sweep.run_status(spec) == "partial" and sweep.checkpoint_steps(spec) == 400
    assert sweep.main([*args, "--total-steps", "600"]) == 0
    assert [r["epoch"] for r in rows(d)] == ["1", "2", "3"] and (d / "notes.txt").read_text() == "mine"
    (d / "checkpoints" / "last.pt").unlink()
    assert trainmod.main(["--resume", str(d), "--total-steps", "800"]) == 0
    assert "epoch_0003.pt" in capsys.readouterr().err  # the fallback is named
    assert [r["epoch"] for r in rows(d)] == ["1", "2", "3", "4"]


@pytest.mark.parametrize("args,message", [
    (["--envs", "line_env:LineWorld-v0,"], "--envs has an empty entry"),
    (["--envs", ",PointGoal"], "--envs has an empty entry"),
    (["--algos", "ppo,,cpo"], "--algos has an empty entry"),
    (["--seeds", ","], "--seeds has an empty entry"),
    (["--seeds", "0,,1"], "--seeds has an empty entry"),
    (["--seeds", "99999999999999999999"], "--seeds N needs 0 < N <= 10000"),
    (["--seeds=-1,2"], "--seeds must be >= 0"),
    (["--total-steps", "0"], "--total-steps must be > 0"),
])
def test_sweep_lists_and_budgets_are_checked_before_anything_is_written(tmp_path, capsys, args, message):
    base = {"--algos": "ppo", "--envs": "PointGoal", "--seeds": "1"}
    for arg in args:
        if "=" in arg:
            flag, value = arg.split("=", 1)
            base[flag] = value
    for flag, value in zip(args[::2], args[1::2]):
        if "=" not in flag:
            base[flag] = value
    argv = [f"{k}={v}" for k, v in base.items()] + ["--out", str(tmp_path / "o")]
    assert sweep.main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not Path("logs").exists()


def test_duplicate_sweep_entries_are_one_run():
    a = sweep.parse_args(["--algos", "ppo,ppo", "--envs", "PointGoal,envs_bullet/PointGoal-v0,PointGoal",
                          "--seeds", "0,0,1", "--out", "o"])
    specs = sweep.specs_from_args(a)
    assert sorted(Path(s.run_dir).name for s in specs) == ["s0", "s1"]
    assert sweep._parse_seeds("10,", 5) == [10]  # a trailing comma makes a one-seed list


def test_ray_backend_writes_the_same_run_directories(tmp_path):
    ray = pytest.importorskip("ray", reason="the Ray backend test needs the optional extra: pip install 'sgpo-diff[ray]'")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        args = ["--algos", "ppo,cpo", "--envs", "PointGoal", "--out", str(tmp_path), "--backend", "ray", *TINY,
                "--total-steps", "200"]
        assert sweep.main(args) == 0
        for a in ("ppo", "cpo"):
            assert [r["total_steps"] for r in rows(tmp_path / "PointGoal" / a / "s0")] == ["200"]
        assert sweep.main(args) == 0  # resumable on Ray as well: both skipped
    finally:
        ray.shutdown()


def test_jackal_runs_are_trained_in_chunks_with_real_env_evaluations(tmp_path):
    args = ["--algos", "ppo", "--envs", "JackalNav", "--out", str(tmp_path), *TINY, "--total-steps", "400",
            "--real-eval-every", "200", "--real-eval-episodes", "1"]
    assert sweep.main(args) == 0
    d = tmp_path / "JackalNav" / "ppo" / "s0"
    with (d / "eval_real.csv").open() as f:
        ev = list(csv.DictReader(f))
    assert [r["total_steps"] for r in ev] == ["200", "400"]
    assert {r["env"] for r in ev} == {"envs_bullet/JackalNavReal-v0"} and all(r["episodes"] == "1" for r in ev)
    assert all(float(r["jc"]) >= 0 and float(r["jc_limit"]) > 0 for r in ev)  # J_C beside the CVs
    assert [r["total_steps"] for r in rows(d)] == ["200", "400"]
    assert sweep.run_status(sweep.specs_from_args(sweep.parse_args(args))[0]) == "done"


def test_plain_algorithms_get_the_legend_text_of_the_paper_preset():
    specs = sweep.specs_from_args(sweep.parse_args(["--algos", "ppo-lag,sgpo,trpo", "--envs", "PointGoal",
                                                    "--out", "unused", "--seeds", "1"]))
    assert [s.title for s in specs] == ["PPO-Lagrangian", "SGPO", "TRPO"]
