"""Config files: YAML read the safe way, sections flattened, the layers merged into a run's config, saved."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import yaml

from sgpo_diff.config.keys import (
    FIELDS,
    RENAMED,
    TrainConfig,
    check_threads,
    check_value,
    section_of,
    sections,
    to_dict,
    validate,
)
from sgpo_diff.config.migrate import PROVENANCE_KEYS, migrate, provenance
from sgpo_diff.envs import expand_env_id
from sgpo_diff.errors import ConfigError
from sgpo_diff.rundir import RunDirError, atomic_write_text, read_regular


def _merge(values: dict, layer: dict, where: str) -> None:
    for k, v in layer.items():
        values[k] = check_value(k, v, where)


MAX_CONFIG_BYTES = 2**20  # a config file of every key is about 3 kB


class _NoAliasLoader(yaml.SafeLoader):
    """yaml.safe_load without anchors and aliases: a config never needs them, and nested aliases (a "billion
    laughs") make a few hundred bytes expand into gigabytes."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.YAMLError(f"uses a YAML alias (*{event.anchor}, line {event.start_mark.line + 1}); config "
                                 f"files may not")
        return super().compose_node(parent, index)


def load_yaml(path: str | Path) -> dict:
    """A config file (``--config``, a run's ``config.yaml``) as a mapping: a regular file of at most
    MAX_CONFIG_BYTES, UTF-8, YAML without aliases. ConfigError (one line, naming the file) otherwise."""
    try:
        text = read_regular(path, MAX_CONFIG_BYTES)
    except OSError as e:
        raise ConfigError(f"cannot read config file {path}: {e.strerror}") from None
    except RunDirError as e:
        raise ConfigError(f"config file {e}") from None
    try:
        data = yaml.load(text, Loader=_NoAliasLoader) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path} is not valid YAML: {' '.join(str(e).split())}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must be a mapping of key: value, got {type(data).__name__}")
    data = flatten(data, f"config file {path}")
    over = data.get("env_overrides")
    if isinstance(over, dict):
        data["env_overrides"] = {e: flatten(v, f"config file {path} env_overrides[{e}]") if isinstance(v, dict) else v
                                 for e, v in over.items()}
    return data


def algo_defaults(algo: str) -> dict:
    """The package's ``configs/<algo>.yaml`` (with its ``env_overrides`` mapping)."""
    name = algo.replace("-", "_") + ".yaml"
    text = resources.files("sgpo_diff").joinpath("configs", name).read_text()
    return yaml.safe_load(text) or {}


def task_defaults(env: str) -> dict:
    """The package's ``configs/tasks.yaml`` entry of ``env``: constants of the task that every algorithm shares."""
    text = resources.files("sgpo_diff").joinpath("configs", "tasks.yaml").read_text()
    return (yaml.safe_load(text) or {}).get(env, {})


def _split_overrides(layer: dict, where: str) -> tuple[dict, dict]:
    layer = dict(layer)
    env_over = layer.pop("env_overrides", {}) or {}
    if not isinstance(env_over, dict) or not all(isinstance(v, dict) for v in env_over.values()):
        raise ConfigError(f"'env_overrides' in {where} must map env IDs to mappings of key: value")
    return layer, env_over


def parse_set(items: list[str]) -> dict:
    """``["key=value", ...]`` -> dict, values parsed as YAML scalars (``3e-4``, ``true``, ``[64, 64]``)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set takes key=value, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = yaml.safe_load(v) if v.strip() else ""
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {item}: the value is not a YAML scalar or list ({' '.join(str(e).split())[:120]})") from None
    return out


def flatten(data: dict, where: str) -> dict:
    """A config mapping with sections (``rrl: {rrl_eps_risk: 0.2}``) as flat keys; flat keys pass through, a key of
    an earlier name (``RENAMED``) under its current name. A key under the wrong section, or given twice, is a
    ConfigError naming it."""
    out: dict = {}
    secs = sections()

    def add(key: str, value) -> None:
        if key in out:
            raise ConfigError(f"{where}: key {key!r} is given twice")
        out[key] = value

    for k, v in data.items():
        if k in secs and isinstance(v, dict):
            for key, value in v.items():
                key = RENAMED.get(key, key)
                if key not in secs[k][1]:
                    hint = (f"; it belongs to section {section_of(key)!r}" if key in FIELDS else "")
                    raise ConfigError(f"{where}: section {k!r} has no key {key!r}{hint}")
                add(key, value)
        else:
            add(RENAMED.get(k, k), v)
    return out


def nest(values: dict) -> dict:
    """Flat config keys grouped by section (the inverse of :func:`flatten`); other keys stay at the top level."""
    out: dict = {}
    for name, (_, keys) in sections().items():
        group = {k: values[k] for k in keys if k in values}
        if group:
            out[name] = group
    return out | {k: v for k, v in values.items() if k not in FIELDS}


def resolve(algo: str | None = None, env: str | None = None, config_file: str | None = None,
            flags: dict | None = None, sets: dict | None = None) -> TrainConfig:
    """Build the run's config from the layers (see the module docstring) and validate it."""
    user, user_env = _split_overrides(load_yaml(config_file), str(config_file)) if config_file else ({}, {})
    user = {k: v for k, v in user.items() if k not in PROVENANCE_KEYS}  # a saved config.yaml works as --config
    flags = {k: v for k, v in (flags or {}).items() if v is not None}
    sets = sets or {}
    algo = sets.get("algo") or algo or user.get("algo") or TrainConfig.algo
    check_value("algo", algo, "--algo")
    defaults, default_env = _split_overrides(algo_defaults(algo), f"configs/{algo}.yaml")
    env = sets.get("env") or env or user.get("env") or defaults.get("env") or TrainConfig.env
    check_value("env", env, "--env")
    env = expand_env_id(env)
    values: dict = {}
    _merge(values, defaults, f"configs/{algo}.yaml")
    _merge(values, task_defaults(env), f"configs/tasks.yaml[{env}]")
    _merge(values, default_env.get(env, {}), f"configs/{algo}.yaml env_overrides[{env}]")
    _merge(values, user, str(config_file))
    _merge(values, user_env.get(env, {}), f"{config_file} env_overrides[{env}]")
    _merge(values, flags, "the command line")
    _merge(values, sets, "--set")
    values["algo"], values["env"] = algo, env
    return check_threads(validate(TrainConfig(**values)))


def save(cfg: TrainConfig, path: str | Path) -> None:
    """Write the config as YAML atomically (a temporary file, then os.replace), with the package version and git
    commit that wrote it (``PROVENANCE_KEYS``; ignored when the config is read back)."""
    atomic_write_text(path, yaml.safe_dump({**nest(to_dict(cfg)), **provenance()}, sort_keys=False))


def load_run_config(path: str | Path, check_env: bool = True) -> TrainConfig:
    """A run directory's saved ``config.yaml``, migrated (:func:`migrate`) and checked like any other layer
    (``check_env``: as for :func:`validate`)."""
    data = migrate({k: v for k, v in load_yaml(path).items() if k not in PROVENANCE_KEYS})
    values = {k: check_value(k, v, str(path)) for k, v in data.items()}
    return validate(TrainConfig(**values), run_dir=Path(path).parent, check_env=check_env)

