"""bench profile: every part of the loop it names is found in a real profile (a renamed function would read 0)."""

from sgpo_diff.bench import profile


def test_profile_of_a_tiny_sgpo_epoch_finds_every_part():
    res = profile.profile_epoch("envs_bullet/PointGoal-v0", "sgpo", steps_per_epoch=400, num_envs=2,
                                sets={"env_kwargs": {"max_episode_steps": 50}})  # episodes end within the epoch
    parts = res["parts"]
    for name, _, _ in profile.PARTS:
        assert parts[name] > 0, f"{name}: no time found; a function it names was renamed or moved"
    assert parts["env stepping"] < parts["rollout"] and parts["safeguard: projection"] < parts[
        "safeguard: all (rows, projection, clip, record)"]
    assert parts["CPO: line search"] < parts["policy update"]
    top = sum(parts[n] for n, depth, _ in profile.PARTS if depth == 0)
    assert abs(top - res["profiled_s"]) < 1e-9 and res["rollout_s"] > 0 and res["update_s"] > 0
    md = profile.markdown(res)
    assert "| rollout |" in md and "look-ahead fit (eq. 12)" in md


def test_per_task_train_bench_gives_a_row_per_task(monkeypatch):
    """bench train's per-task table: one row per task with the bare env's rate and both algorithms' (the run
    itself is stubbed: the real one is a benchmark, never a test)."""
    from sgpo_diff.bench import train as bench_train

    calls = []

    def fake_measure(num_envs, epochs, spe, algo, env):
        calls.append((algo, env, num_envs))
        return {"end_to_end": 500.0 if algo == "sgpo" else 600.0}

    monkeypatch.setattr(bench_train, "measure", fake_measure)
    monkeypatch.setattr(bench_train, "bare_rate", lambda env, seconds: 1000.0)
    md = bench_train.per_task(2, 1000, ("envs_bullet/PointGoal-v0", "envs_bullet/JackalNav-v0"))
    assert "| PointGoal-v0 | 1,000 | 600 | 500 | 0.50 | 1.20x |" in md and "| JackalNav-v0 |" in md
    assert calls == [("cpo", "envs_bullet/PointGoal-v0", 8), ("sgpo", "envs_bullet/PointGoal-v0", 8),
                     ("cpo", "envs_bullet/JackalNav-v0", 8), ("sgpo", "envs_bullet/JackalNav-v0", 8)]
