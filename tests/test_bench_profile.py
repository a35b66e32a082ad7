"""bench profile: every part of the loop it names is found in a real profile (a renamed function would read 0)."""
import pytest

from sgpo_diff.bench import profile


@pytest.mark.parametrize("vector", ["sync", "threads"])  # (threads: the envs step where cProfile does not look)
def test_profile_of_a_tiny_sgpo_epoch_finds_every_part(vector):
    res = profile.profile_epoch("envs_bullet/PointGoal-v0", "sgpo", steps_per_epoch=400, num_envs=2,
                                sets={"env_kwargs": {"max_episode_steps": 50},  # episodes end within the epoch
                                      "vector": vector})
    parts = res["parts"]
    for name, _, _ in profile.PARTS:
        assert parts[name] > 0, f"{name}: no time found; a function it names was renamed or moved"
    assert parts["env stepping"] < parts["rollout"] and parts["safeguard: projection"] < parts[
        "safeguard: all (rows, projection, clip, record)"]
    assert parts["CPO: line search"] < parts["policy update"]
    top = sum(parts[n] for n, depth, _ in profile.PARTS if depth == 0)
    assert abs(top - res["profiled_s"]) < 1e-9 and res["rollout_s"] > 0 and res["update_s"] > 0
    assert top <= res["train_s"]  # disjoint pieces of the profiled training
    md = profile.markdown(res)
    assert "| rollout |" in md and "look-ahead fit (eq. 12)" in md


def test_a_part_of_functions_that_call_one_another_counts_the_outer_one_once():
    """SGPO's update calls CPO's: the policy update is the outer cumulative time, not the sum of both; the parts of
    separate functions (the normaliser's normalize and update) add up."""
    from types import SimpleNamespace

    table = {("/x/sgpo_diff/algos/sgpo.py", 126, "update"): (2, 2, 0.01, 2.0, {}),
             ("/x/sgpo_diff/algos/cpo.py", 43, "update"): (2, 2, 0.01, 1.5, {}),
             ("/x/sgpo_diff/nn.py", 10, "normalize"): (9, 9, 0.1, 0.3, {}),
             ("/x/sgpo_diff/nn.py", 20, "update"): (2, 2, 0.1, 0.2, {})}
    parts = profile.part_times(SimpleNamespace(stats=table))
    assert parts["policy update"] == 2.0 and parts["observation normaliser"] == 0.5 and parts["rollout"] == 0.0


def test_per_task_train_bench_gives_a_row_per_task(monkeypatch):
    """bench train's per-task table: one row per task with the bare env's rate and both algorithms', over rounds
    that alternate which algorithm trains first; each rate is one epoch's steps over the median epoch pooled over
    the rounds, so one slow run moves no figure far (the runs themselves are stubbed: the real one is a benchmark,
    never a test)."""
    from sgpo_diff.bench import train as bench_train

    calls = []

    def fake_measure(num_envs, epochs, spe, algo, env):
        calls.append((algo, env, num_envs))
        slow = 10.0 if (algo, len(calls)) == ("sgpo", 2) else 1.0  # one slow SGPO run: its epochs 10x as long
        return {"epoch_wall": [slow * (2.0 if algo == "sgpo" else 1.6)] * epochs}

    bare = iter([900.0, 1000.0, 5000.0, 1000.0, 1100.0, 2000.0])
    monkeypatch.setattr(bench_train, "measure", fake_measure)
    monkeypatch.setattr(bench_train, "bare_rate", lambda env, seconds: next(bare))
    md = bench_train.per_task(2, 1000, ("envs_bullet/PointGoal-v0", "envs_bullet/JackalNav-v0"), rounds=3)
    # PointGoal: bare median 1,000; CPO 1000 / 1.6 s = 625; SGPO's epochs (20, 20, 2, 2, 2, 2) have median 2 s
    assert "| PointGoal-v0 | 1,000 | 625 | 500 | 0.50 | 1.25x |" in md and "| JackalNav-v0 | 1,100 | 625 | 500 |" in md
    assert "3 alternating rounds" in md
    order = [("cpo", "sgpo"), ("sgpo", "cpo"), ("cpo", "sgpo")]
    assert calls == [(a, env, 8) for env in ("envs_bullet/PointGoal-v0", "envs_bullet/JackalNav-v0")
                     for pair in order for a in pair]
    with pytest.raises(ValueError, match="rounds must be at least 1"):
        bench_train.per_task(2, 1000, ("envs_bullet/PointGoal-v0",), rounds=0)


def test_train_bench_epochs_are_the_progress_rows_wall_steps():
    """An epoch's end-to-end seconds: the first measured epoch's rollout and update, then the wall-time column's
    steps (progress row and checkpoint included); the rate over them is the runs' steps over their whole time."""
    from sgpo_diff.bench import train as bench_train

    rows = [{"wall_time": "5.0", "rollout_s": "1.5", "update_s": "0.5"},
            {"wall_time": "7.5", "rollout_s": "1.5", "update_s": "0.5"},
            {"wall_time": "9.0", "rollout_s": "1.0", "update_s": "0.3"}]
    assert bench_train.epoch_walls(rows) == [2.0, 2.5, 1.5]
    assert bench_train.rate(rows, 1000) == 3000 / 6.0


def test_train_bench_cli_takes_tasks_and_rounds(monkeypatch, capsys):
    """``bench train --tasks NAME --rounds R``: the per-task table alone, for the matching tasks, over R rounds; a
    name no task has, --rounds below 1 or on a bench without rounds are refused with a one-line error."""
    from sgpo_diff.bench import main
    from sgpo_diff.bench import train as bench_train

    got = []
    monkeypatch.setattr(bench_train, "per_task", lambda epochs, spe, tasks, rounds: got.append(
        (epochs, spe, tasks, rounds)) or "TABLE")
    assert main(["train", "--tasks", "Jackal,CarGoal", "--rounds", "3"]) == 0 and "TABLE" in capsys.readouterr().out
    assert got == [(3, 8000, ("envs_bullet/CarGoal-v0", "envs_bullet/JackalNav-v0"), 3)]
    # a name picks the tasks whose name begins with it: PointGoal is not SafetyPointGoal1 (was: any ID containing it)
    assert main(["train", "--tasks", "PointGoal"]) == 0 and got[-1][2] == ("envs_bullet/PointGoal-v0",)
    assert main(["train", "--tasks", "SafetyPoint,envs_bullet/Doggo"]) == 0
    assert got.pop()[2] == ("envs_bullet/DoggoGoal-v0", "sgpo_diff/SafetyPointGoal1-v0") and got.pop()
    assert main(["train", "--tasks", "Nope"]) == 2 and "its tasks: envs_bullet/PointGoal-v0" in capsys.readouterr().err
    assert main(["train", "--rounds", "0"]) == 2 and "at least 1, got 0" in capsys.readouterr().err
    assert main(["envs", "--rounds", "2"]) == 2 and "compare, compare-train and train only" in capsys.readouterr().err
    assert got == [(3, 8000, ("envs_bullet/CarGoal-v0", "envs_bullet/JackalNav-v0"), 3)]


def test_lanes_bench_runs_its_commands_at_once_and_reads_their_rates(tmp_path, monkeypatch):
    """bench lanes: its train command is one train accepts (every key resolves), the runs of a lane start
    together and each rate is read from its own progress.csv; the table reports the lower lane against the rate
    alone (the trainings themselves are stubbed: the real one is a benchmark, never a test)."""
    import sys

    from sgpo_diff import train
    from sgpo_diff.bench import lanes

    cmd = lanes.command("sgpo", "envs_bullet/CarGoal-v0", 1, 3, 8000, tmp_path, {"vector": "sync"})
    cfg, run_dir, resume = train._resolve_from_args(train.parse_args(cmd[3:]))
    assert (cfg.seed, cfg.total_steps, cfg.steps_per_epoch, cfg.vector, cfg.tensorboard) == (1, 24000, 8000, "sync",
                                                                                           False)
    assert run_dir == tmp_path / "s1" and not resume
    rows = [{"wall_time": "2.0", "rollout_s": "1.5", "update_s": "0.5"},
            {"wall_time": "4.0", "rollout_s": "1.5", "update_s": "0.5"}]
    assert lanes.rate(rows, 1000) == 2000 / 4.0  # the first row's own epoch counts: from 0 s to 4 s
    writer = ("import csv, sys, time; from pathlib import Path; d = Path(sys.argv[1]); d.mkdir(); w = csv.writer("
              "(d / 'progress.csv').open('w')); w.writerow(['wall_time', 'rollout_s', 'update_s']); "
              "[w.writerow([t, 0.5, 0.5]) for t in (1.0, 2.0, float(sys.argv[2]))]")
    dirs = [tmp_path / "a", tmp_path / "b"]
    got = lanes.run_together([[sys.executable, "-c", writer, str(dirs[0]), "3.0"],
                              [sys.executable, "-c", writer, str(dirs[1]), "5.0"]], dirs, 100)
    assert got == [200 / 2.0, 200 / 4.0]
    with pytest.raises(RuntimeError, match="failed"):
        lanes.run_together([[sys.executable, "-c", "raise SystemExit(3)"]], dirs[:1], 100)
    dirs = [tmp_path / "c", tmp_path / "d"]  # in autogroups of their own, as the sweep starts its jobs
    writers = [[sys.executable, "-c", writer, str(d), t] for d, t in zip(dirs, ("3.0", "5.0"))]
    assert lanes.run_together(writers, dirs, 100, own_autogroups=True) == got
    from sgpo_diff import safety_gymnasium
    from sgpo_diff.experiments import sweep

    assert not sweep._LIVE  # every job waited for
    monkeypatch.setattr(lanes, "lanes", lambda env, sets, epochs, steps_per_epoch: {
        "alone": 1000.0, "lanes": [900.0, 700.0], "kept": 0.7})
    monkeypatch.setattr(lanes, "mixed", lambda epochs, steps_per_epoch: {
        "alone": [1000.0, 800.0], "one autogroup": [250.0, 700.0], "autogroups": [900.0, 480.0]})
    monkeypatch.setattr(safety_gymnasium, "worker_python", lambda: sys.executable)
    md = lanes.run(tasks=(("envs_bullet/PointGoal-v0", {}),))
    assert "| PointGoal-v0 | default | 1,000 | 900 | 700 | 0.70 |" in md and "target: each lane >= 0.8" in md
    assert "| plain processes, one autogroup | 250 | 700 | 0.25 |" in md
    assert "| an autogroup each (as the sweep starts them) | 900 | 480 | 0.60 |" in md
    assert "two tasks side by side" not in lanes.run(tasks=(("envs_bullet/PointGoal-v0", {}),), only=["PointGoal-v0"])
    # --tasks: only the matching rows (every vector env kind of Safety-Gymnasium's task), and a bad name refused
    only = lanes.run(tasks=(("envs_bullet/PointGoal-v0", {}), ("envs_bullet/JackalNav-v0", {"vector": "sync"})),
                     only=["Jackal"])
    assert "| JackalNav-v0 | sync |" in only and "| PointGoal-v0" not in only and "two tasks side by side" in only
    assert [s["vector"] for e, s in lanes.TASKS if "Safety" in e] == ["async", "sync", "threads"]
    from sgpo_diff.bench import main

    assert main(["lanes", "--tasks", "Nope"]) == 2 and main(["safeguard", "--tasks", "PointGoal"]) == 2
    assert main(["profile", "--tasks", "Nope"]) == 2


def test_floor_sums_the_runs_steps_and_time_against_the_bare_rate(tmp_path, monkeypatch, capsys):
    """bench floor on two committed-style runs and an RRL run with its offline phase: the env steps and seconds
    summed per task (offline included), the floor their steps over the bare rate; a missing folder is one line."""
    from sgpo_diff.bench import floor
    from sgpo_diff.bench import train as bench_train
    from sgpo_diff.bench.__init__ import main

    for name, algo, wall in (("a", "cpo", 100.0), ("b", "rrl", 300.0)):
        d = tmp_path / "runs" / name
        d.mkdir(parents=True)
        (d / "config.yaml").write_text(f"algo: {algo}\nenv: envs_bullet/PointGoal-v0\nseed: 0\n"
                                       "steps_per_epoch: 1000\ncost_limit_per_step: 0.025\n")
        (d / "progress.csv").write_text("total_steps,epoch,ep_cv,ep_return,wall_time\n"
                                        f"1000,1,1,1,{wall / 2}\n2000,2,1,1,{wall}\n")
    (tmp_path / "runs" / "b" / "offline.csv").write_text("offline_steps,offline_cv,offline_s\n1000,5,50.0\n")
    sums = floor.totals([tmp_path / "runs"])
    assert sums == {"envs_bullet/PointGoal-v0": {"runs": 2, "steps": 5000, "seconds": 450.0}}
    md = floor.table(sums, {"envs_bullet/PointGoal-v0": 10.0})  # floor 500 s: 0.14 h; run time 450 s
    assert "| PointGoal-v0 | 2 | 5,000 | 10 | 0.14 | 0.12 | 0.90x |" in md and "| all | 2 | 5,000 |" in md
    monkeypatch.setattr(bench_train, "bare_rate", lambda env, seconds: 10.0)
    assert main(["floor", "--runs", str(tmp_path / "runs")]) == 0 and "0.90x" in capsys.readouterr().out
    assert main(["floor"]) == 2 and "floor needs --runs" in capsys.readouterr().err
    assert main(["floor", "--runs", str(tmp_path / "none")]) == 2 and "not a directory" in capsys.readouterr().err


def _fake_run(d, algo, env, steps, wall, offline=None):
    d.mkdir(parents=True)
    (d / "config.yaml").write_text(f"algo: {algo}\nenv: {env}\nseed: 0\nsteps_per_epoch: {steps // 2}\n"
                                   "cost_limit_per_step: 0.025\n")
    (d / "progress.csv").write_text("total_steps,epoch,ep_cv,ep_return,wall_time\n"
                                    f"{steps // 2},1,1,1,{wall / 2}\n{steps},2,1,1,{wall}\n")
    if offline:
        (d / "offline.csv").write_text(f"offline_steps,offline_cv,offline_s\n{offline[0]},5,{offline[1]}\n")


def test_floor_projects_a_samples_seconds_per_step_onto_other_runs(tmp_path, monkeypatch, capsys):
    """--project: each target run's steps at the sample's seconds per step of its task and algorithm (RRL's
    offline phase at its own rate), an algorithm the sample lacks at its task's rate, a task it lacks left out."""
    from sgpo_diff.bench import floor
    from sgpo_diff.bench import train as bench_train
    from sgpo_diff.bench.__init__ import main

    point, car = "envs_bullet/PointGoal-v0", "envs_bullet/CarGoal-v0"
    _fake_run(tmp_path / "sample" / "a", "cpo", point, 2000, 100.0)  # 0.05 s per step
    _fake_run(tmp_path / "sample" / "b", "rrl", point, 2000, 300.0, (1000, 50.0))  # 0.15; offline 0.05
    _fake_run(tmp_path / "fig" / "a", "cpo", point, 4000, 1.0)  # 4000 x 0.05 = 200 s
    _fake_run(tmp_path / "fig" / "b", "rrl", point, 4000, 1.0, (2000, 1.0))  # 4000 x 0.15 + 2000 x 0.05 = 700 s
    _fake_run(tmp_path / "fig" / "c", "ppo", point, 2000, 1.0)  # PointGoal's rate, 400 s / 4000 steps: 200 s
    _fake_run(tmp_path / "fig" / "d", "cpo", car, 2000, 1.0)  # no CarGoal run in the sample: left out
    onto = floor.projected([tmp_path / "sample"], [tmp_path / "fig"])
    assert onto == {point: {"runs": 3, "steps": 12000, "seconds": pytest.approx(1100.0), "fallback": 1}}
    with pytest.raises(ValueError, match="no run of any task"):
        floor.projected([tmp_path / "sample"], [tmp_path / "fig" / "d"])
    monkeypatch.setattr(bench_train, "bare_rate", lambda env, seconds: 20.0)  # floor 12000 / 20 = 600 s
    assert main(["floor", "--runs", str(tmp_path / "sample"), "--project", str(tmp_path / "fig")]) == 0
    out = capsys.readouterr().out
    assert "| PointGoal-v0 | 3 | 12,000 | 20 | 0.17 | 0.31 | 1.83x |" in out and "1 of them, of an algorithm" in out
    assert main(["train", "--project", str(tmp_path / "fig")]) == 2
    assert "--project is an option of floor only" in capsys.readouterr().err


def test_compare_train_alternates_the_trees_and_runs_each_trees_own_code(tmp_path, monkeypatch):
    """bench compare-train: the trees alternate between rounds, the ratio is of the sums, and a tree's commands
    import that tree's sgpo_diff (its PYTHONPATH first); the trainings themselves are stubbed (a benchmark, never
    a test)."""
    from sgpo_diff.bench import compare_train as ct

    other = tmp_path / "other"
    (other / "sgpo_diff").mkdir(parents=True)
    (other / "sgpo_diff" / "__init__.py").write_text("")
    (other / "sgpo_diff" / "train.py").write_text("")
    out = ct._run(other, ["-c", "import sgpo_diff; print(sgpo_diff.__file__)"]).stdout.strip()
    assert out == str(other / "sgpo_diff" / "__init__.py")
    with pytest.raises(RuntimeError, match="failed"):
        ct._run(other, ["-c", "raise SystemExit(1)"])
    calls = []
    monkeypatch.setattr(ct, "bare", lambda tree, env: calls.append(("bare", tree)) or (100.0 if tree == other else 300.0))
    monkeypatch.setattr(ct, "train_rate", lambda tree, env, algo, epochs, spe=8000: (
        calls.append((algo, tree)) or (50.0 if tree == other else 75.0)))
    md = ct.compare_train(other, "sgpo_diff/SafetyPointGoal1-v0", rounds=2)
    assert [c[1] == other for c in calls] == [False] * 3 + [True] * 6 + [False] * 3  # this, other | other, this
    assert "| bare env loop (resets included) | 300, 300 | 100, 100 | 3.00x |" in md
    assert "| SGPO end to end | 75, 75 | 50, 50 | 1.50x |" in md and "| CPO end to end |" in md
    with pytest.raises(ValueError, match="not a sgpo-diff checkout"):
        ct.compare_train(tmp_path, "envs_bullet/PointGoal-v0")
