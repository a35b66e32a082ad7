"""Config layers, precedence and fail-fast validation; the training CLI's --help and error exits."""

import dataclasses
import functools
import subprocess
import sys

import pytest
import yaml

from sgpo_diff import config as cfgmod
from sgpo_diff.config import ConfigError, TrainConfig
from sgpo_diff.train import main as train_main

PY = sys.executable


@functools.cache
def train_help() -> subprocess.CompletedProcess:
    """``python -m sgpo_diff.train --help``, run once for the tests that read it (each start costs seconds)."""
    return subprocess.run([PY, "-m", "sgpo_diff.train", "--help"], capture_output=True, text=True, timeout=120)


def test_defaults_and_every_algo_yaml_resolve():
    cfg = cfgmod.resolve()
    assert (cfg.algo, cfg.env, cfg.seed) == ("sgpo", "envs_bullet/PointGoal-v0", 0)
    for algo in cfgmod.ALGO_NAMES:
        assert cfgmod.resolve(algo).algo == algo
        cfgmod.algo_defaults(algo)  # the packaged YAML exists and parses


def test_each_algo_yaml_holds_only_what_differs_from_the_dataclass():
    """configs/<algo>.yaml (and its env_overrides) sets no key to the value it would have without it: the defaults
    live in one place, TrainConfig."""
    for algo in cfgmod.ALGO_NAMES:
        layer, env_over = cfgmod.files._split_overrides(cfgmod.algo_defaults(algo), algo)
        same = [k for k, v in layer.items() if k != "algo" and v == cfgmod.FIELDS[k].default]
        same += [k for k, v in layer.items() if cfgmod.FIELDS[k].default_factory is not dataclasses.MISSING
                 and v == cfgmod.FIELDS[k].default_factory()]
        assert not same, f"configs/{algo}.yaml repeats the dataclass defaults of {same}"
        for env, over in env_over.items():
            base = cfgmod.to_dict(cfgmod.resolve(algo, env, sets={}))  # with the override
            assert over, f"configs/{algo}.yaml has an empty override for {env}"
            for k, v in over.items():
                without = {**layer, **cfgmod.task_defaults(env)}.get(k, getattr(cfgmod.TrainConfig, k, None))
                assert v != without and base[k] == v, (algo, env, k)
    assert cfgmod.resolve("sl").horizons == [1] and cfgmod.resolve("sl").eta == 0.0


def test_migrate_gives_old_run_configs_the_values_those_runs_used():
    old_sgpo = cfgmod.migrate({"algo": "sgpo", "seed": 1})
    assert (old_sgpo["sg_feasibility"], old_sgpo["lookahead_activation"], old_sgpo["terminal_cost"]) == (
        "box", "tanh", "zero")
    assert cfgmod.migrate({"algo": "rrl"})["rrl_offline_steps"] == 0 and "rrl_offline_steps" not in cfgmod.migrate(
        {"algo": "ppo"})
    assert "sg_feasibility" not in cfgmod.migrate({"algo": "cpo"})
    today = cfgmod.to_dict(cfgmod.resolve("sgpo"))
    assert cfgmod.migrate(today) == today  # a config of today's keys is left alone


def test_precedence_yaml_env_override_file_flags_set(tmp_path, monkeypatch):
    f = tmp_path / "my.yaml"
    f.write_text(yaml.safe_dump({"delta": 0.02, "gamma": 0.98, "cg_iters": 7,
                                 "env_overrides": {"envs_bullet/CarGoal-v0": {"gamma": 0.97}}}))
    cfg = cfgmod.resolve("cpo", "envs_bullet/PointGoal-v0", str(f), {"seed": 3, "num_envs": 4}, {"cg_iters": 12})
    assert (cfg.delta, cfg.gamma, cfg.cg_iters, cfg.seed, cfg.num_envs) == (0.02, 0.98, 12, 3, 4)
    car = cfgmod.resolve("cpo", "envs_bullet/CarGoal-v0", str(f))
    assert car.gamma == 0.97  # the file's env override beats its top level
    # the packaged per-env override layer applies before the user's file
    monkeypatch.setattr(cfgmod.files, "algo_defaults",
                        lambda algo: {"algo": algo, "delta": 0.01,
                                      "env_overrides": {"envs_bullet/CarGoal-v0": {"delta": 0.005, "lam": 0.9}}})
    car2 = cfgmod.resolve("cpo", "envs_bullet/CarGoal-v0", str(f))
    assert (car2.delta, car2.lam) == (0.02, 0.9)
    assert cfgmod.resolve("cpo", "envs_bullet/CarGoal-v0").delta == 0.005


@pytest.mark.parametrize("sets, match", [
    ({"detla": 0.1}, "unknown config key 'detla'.*Did you mean delta"),
    ({"num_envs": "four"}, "'num_envs'.*must be int, got 'four'"),
    ({"gamma": True}, "'gamma'.*must be float"),
    ({"vector": "forked"}, "'vector'.*one of sync, async, threads"),
    ({"hidden": [64, -1]}, "'hidden'.*layer widths, each an int from 1 to 4096"),
    ({"hidden": [100_000_000, 100_000_000]}, "'hidden'.*from 1 to 4096"),
    ({"lookahead_hidden": [64] * 17}, "'lookahead_hidden'.*1 to 16 layer widths"),
    ({"num_envs": 100_000, "steps_per_epoch": 100_000}, "num_envs must be at most 1024"),
    ({"steps_per_epoch": 1001, "num_envs": 8}, "multiple of num_envs"),
    ({"gamma": 1.0}, "gamma < 1"),
    ({"delta": 0.0}, "'delta' must be > 0"),
])
def test_bad_values_fail_fast(sets, match):
    with pytest.raises(ConfigError, match=match):
        cfgmod.resolve("cpo", sets=sets)


def test_unknown_env_and_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="unknown env ID 'envs_bullet/PointGoal-v9'.*Did you mean"):
        cfgmod.resolve("cpo", "envs_bullet/PointGoal-v9")
    with pytest.raises(ConfigError, match="cannot read config file"):
        cfgmod.resolve("cpo", config_file=str(tmp_path / "missing.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("delta: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        cfgmod.resolve("cpo", config_file=str(bad))
    typo = tmp_path / "typo.yaml"
    typo.write_text("gama: 0.9\n")
    with pytest.raises(ConfigError, match=f"unknown config key 'gama' in {typo}.*Did you mean gamma"):
        cfgmod.resolve("cpo", config_file=str(typo))
    with pytest.raises(ConfigError, match="key=value"):
        cfgmod.parse_set(["delta0.1"])


def test_parse_set_and_roundtrip(tmp_path):
    assert cfgmod.parse_set(["pi_lr=0.001", "tensorboard=false", "hidden=[32, 32]"]) == {
        "pi_lr": 0.001, "tensorboard": False, "hidden": [32, 32]}
    cfg = cfgmod.resolve("ppo", sets=cfgmod.parse_set(["total_steps=3e5", "pi_lr=1e-3"]))
    assert cfg.total_steps == 300000 and isinstance(cfg.total_steps, int) and cfg.pi_lr == 1e-3
    with pytest.raises(ConfigError, match="must be int, got 2.5"):
        cfgmod.resolve("ppo", sets={"num_envs": 2.5})
    cfgmod.save(cfg, tmp_path / "config.yaml")
    assert cfgmod.load_run_config(tmp_path / "config.yaml") == cfg
    assert isinstance(cfg, TrainConfig)


def test_cli_help_and_errors(tmp_path, capsys):
    out = train_help()
    assert out.returncode == 0
    for opt in ("--algo", "--env", "--total-steps", "--seed", "--num-envs", "--config", "--set", "--logdir",
                "--resume"):
        assert opt in out.stdout
    assert train_main(["--set", "detla=0.1", "--logdir", str(tmp_path)]) == 2
    assert "unknown config key 'detla'" in capsys.readouterr().err
    assert train_main(["--env", "Nope-v0", "--logdir", str(tmp_path)]) == 2
    assert "unknown env ID 'Nope-v0'" in capsys.readouterr().err
    assert train_main(["--resume", str(tmp_path / "nothing")]) == 2
    assert "no config.yaml" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train_main(["--algo", "sac"])
    assert not any(tmp_path.iterdir())  # nothing was created by the failed runs


def test_runs_saved_before_sg_feasibility_load_with_box_feasibility(tmp_path):
    """A saved SGPO/SL config without the key was trained with feasibility in the action box."""
    cfg = cfgmod.resolve("sgpo")
    assert cfg.sg_feasibility == "rows" and cfg.guide_target == "executed"  # the paper's default
    cfgmod.save(cfg, tmp_path / "config.yaml")
    assert cfgmod.load_run_config(tmp_path / "config.yaml").sg_feasibility == "rows"
    data = cfgmod.load_yaml(tmp_path / "config.yaml")  # flat keys (the file is written by section)
    del data["sg_feasibility"]
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(data))
    assert cfgmod.load_run_config(tmp_path / "config.yaml").sg_feasibility == "box"
    with pytest.raises(cfgmod.ConfigError, match="sg_feasibility"):
        cfgmod.resolve("sgpo", sets={"sg_feasibility": "inside"})


def test_every_config_key_has_a_meaning_and_the_readme_table_is_generated_from_them():
    from pathlib import Path

    described = cfgmod.describe()
    assert set(described) == set(cfgmod.FIELDS)
    assert all(meaning for _, meaning in described.values()), [k for k, (_, m) in described.items() if not m]
    readme = (Path(__file__).parents[1] / "docs" / "training.md").read_text()
    table = readme.split("<!-- config-keys:start -->\n")[1].split("\n<!-- config-keys:end -->")[0]
    assert table == cfgmod.keys_table()
    help_text = train_help().stdout
    assert all(f"  {k} = " in help_text for k in described)
    assert "  algo = 'sgpo': update rule" in help_text


def test_the_keys_are_grouped_by_concern_and_files_may_nest_them():
    """Every key is in exactly one section; config.yaml is written by section and reads back to the same config;
    a file may mix nested and flat keys; a key under the wrong section or given twice is refused, naming it."""
    secs = cfgmod.sections()
    listed = [k for _, keys in secs.values() for k in keys]
    assert sorted(listed) == sorted(cfgmod.FIELDS) and len(listed) == len(set(listed))
    assert {"run", "safeguard", "trust_region", "rrl"} <= set(secs)
    assert all(k.startswith("rrl_") for k in secs["rrl"][1]) and "horizons" in secs["safeguard"][1]
    cfg = cfgmod.resolve("sgpo", sets={"sg_margin_lr": 0.5, "seed": 4})
    data = cfgmod.nest(cfgmod.to_dict(cfg))
    assert data["safeguard"]["sg_margin_lr"] == 0.5 and data["run"]["seed"] == 4 and "seed" not in data
    assert cfgmod.flatten(data, "x") == cfgmod.to_dict(cfg)

def test_a_saved_config_is_nested_and_loads_as_flat_or_nested(tmp_path):
    cfg = cfgmod.resolve("rrl", sets={"rrl_eps_risk": 0.2})
    cfgmod.save(cfg, tmp_path / "config.yaml")
    raw = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert raw["rrl"]["rrl_eps_risk"] == 0.2 and "rrl_eps_risk" not in raw and "git_commit" in raw
    assert cfgmod.load_run_config(tmp_path / "config.yaml") == cfg
    flat = tmp_path / "flat.yaml"  # the layout of earlier versions
    flat.write_text(yaml.safe_dump(cfgmod.to_dict(cfg)))
    assert cfgmod.load_run_config(flat) == cfg
    user = tmp_path / "user.yaml"
    user.write_text("safeguard:\n  sg_margin_lr: 0.25\neta: 0.3\nenv_overrides:\n  envs_bullet/PointGoal-v0:\n"
                    "    lookahead:\n      lookahead_iters: 7\n")
    got = cfgmod.resolve("sgpo", "PointGoal", str(user))
    assert (got.sg_margin_lr, got.eta, got.lookahead_iters) == (0.25, 0.3, 7)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("rrl:\n  horizons: [1]\n")
    with pytest.raises(cfgmod.ConfigError, match="section 'rrl' has no key 'horizons'; it belongs to section 'safeguard'"):
        cfgmod.resolve("sgpo", config_file=str(wrong))
    twice = tmp_path / "twice.yaml"
    twice.write_text("eta: 0.2\nguide:\n  eta: 0.3\n")
    with pytest.raises(cfgmod.ConfigError, match="'eta' is given twice"):
        cfgmod.resolve("sgpo", config_file=str(twice))


def test_cost_k_is_read_as_cost_sharpness_and_typing_it_says_so(tmp_path):
    old = tmp_path / "config.yaml"
    data = cfgmod.to_dict(cfgmod.resolve("cpo"))
    data["cost_K"] = data.pop("cost_sharpness") / 4  # a run saved under the earlier name
    old.write_text(yaml.safe_dump(data))
    assert cfgmod.load_run_config(old).cost_sharpness == 10.0
    with pytest.raises(cfgmod.ConfigError, match="'cost_K' in --set is now called 'cost_sharpness'"):
        cfgmod.resolve("cpo", sets={"cost_K": 10.0})
    both = tmp_path / "both.yaml"  # the earlier and the current name at once: the key is given twice
    both.write_text("cost_K: 10.0\ncost_sharpness: 20.0\n")
    with pytest.raises(cfgmod.ConfigError, match="'cost_sharpness' is given twice"):
        cfgmod.resolve("cpo", config_file=str(both))
