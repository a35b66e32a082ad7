"""Training configuration: the keys by concern, YAML defaults per algorithm with per-env overrides, validation.

The keys live in one dataclass, grouped into sections (:func:`sections`: the run's, the cost's, the critics',
PPO's, the trust region's, the safeguard's, the look-ahead networks', the guide loss's, RRL's); a key keeps its
name in every section, so ``--set rrl_eps_risk=0.2`` and ``rrl: {rrl_eps_risk: 0.2}`` in a file are the same.
A run's ``config.yaml`` is written by section; flat files (and those of earlier versions) read the same.

Precedence (later wins): the dataclass defaults < ``configs/<algo>.yaml`` < ``configs/tasks.yaml[env]`` (task
constants shared by every algorithm: the cost's K, d_step) < ``configs/<algo>.yaml``'s ``env_overrides[env]`` <
``--config FILE`` (and that file's ``env_overrides[env]``) < the command-line flags < ``--set key=value``.
Unknown keys, wrong types, bad choices and unknown env IDs raise ``ConfigError`` before anything runs.

The package: ``keys`` (TrainConfig, its sections, choices and checks), ``files`` (YAML files, the layers, saving
and reading a run's config.yaml), ``migrate`` (what a saved run needs to read as today's, and its provenance).
"""

from sgpo_diff.config.files import (
    MAX_CONFIG_BYTES,
    algo_defaults,
    flatten,
    load_run_config,
    load_yaml,
    nest,
    parse_set,
    resolve,
    save,
    task_defaults,
)
from sgpo_diff.config.keys import (
    ALGO_NAMES,
    CHOICES,
    FIELDS,
    MAX_ENVS,
    MAX_LAYERS,
    MAX_WIDTH,
    RENAMED,
    TrainConfig,
    check_threads,
    check_value,
    check_widths,
    describe,
    keys_table,
    section_of,
    sections,
    to_dict,
    validate,
)
from sgpo_diff.config.migrate import BEFORE_KEY_EXISTED, PROVENANCE_KEYS, migrate, provenance
from sgpo_diff.errors import ConfigError, one_line

__all__ = ["ALGO_NAMES", "BEFORE_KEY_EXISTED", "CHOICES", "FIELDS", "MAX_CONFIG_BYTES", "MAX_ENVS", "MAX_LAYERS",
           "MAX_WIDTH", "PROVENANCE_KEYS", "RENAMED", "ConfigError", "TrainConfig", "algo_defaults", "check_threads",
           "check_value", "check_widths", "describe", "flatten", "keys_table", "load_run_config", "load_yaml",
           "migrate", "nest", "one_line", "parse_set", "provenance", "resolve", "save", "section_of", "sections",
           "task_defaults", "to_dict", "validate"]
