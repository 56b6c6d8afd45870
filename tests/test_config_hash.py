"""The configuration hash that names multirun folders stays what it was when keys are added.

A sweep rerun skips its finished runs by finding their folders; a new key at a value that
behaves as before must not rename them. ``tests/data/hashed_keys.json`` lists the keys each
algorithm's hash covers: a key added since fails here until it is either put in
``config.HASH_NEUTRAL`` with its neutral value, or (renaming every sweep folder, on purpose)
added to that file.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

import code_torchrl.train  # noqa: F401  (registers the structured configs)
from code_torchrl.algorithms import ALGORITHMS
from code_torchrl.config import HASH_NEUTRAL, comparable, config_hash

HASHED = json.loads((Path(__file__).parent / "data" / "hashed_keys.json").read_text())

#: folder hashes of sweeps made before algo.policy_delay, algo.buffer_steps and train.init_from existed
BEFORE = [
    ([], "52a0aaac"),
    (["+experiment=mission", "+preset=3u2o", "seed=0"], "1ef999a4"),
    (["algo=vdn", "env=3u2o", "reward=min"], "a2cb3dbb"),
    (["algo=mappo"], "ab298fc8"),
    (["algo=coma", "tuning=legacy"], "64261ce0"),
]


def compose_cfg(*overrides: str):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose("config", overrides=[*overrides, "run_dir=."])


@pytest.mark.parametrize("overrides, digest", BEFORE)
def test_earlier_sweep_folders_keep_their_names(overrides, digest):
    assert config_hash(compose_cfg(*overrides)) == digest


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_hashed_key_is_known(name):
    keys = sorted(k for k in comparable(compose_cfg(f"algo={name}")) if k not in HASH_NEUTRAL)
    assert name in HASHED, f"algo={name} is new: add its keys to tests/data/hashed_keys.json"
    new = sorted(set(keys) - set(HASHED[name]))
    assert not new, (f"{new} would rename every multirun folder of algo={name}: put them in config.HASH_NEUTRAL "
                     "with the value that behaves as before, or add them to tests/data/hashed_keys.json")


def test_a_neutral_key_set_otherwise_changes_the_hash():
    base = config_hash(compose_cfg())
    for override in ("algo.policy_delay=2", "algo.buffer_steps=1000", "train.init_from=x.pt"):
        assert config_hash(compose_cfg(override)) != base, override
