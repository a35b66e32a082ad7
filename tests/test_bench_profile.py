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
