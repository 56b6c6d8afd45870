"""Options removed from the schema (``config.REMOVED_OPTIONS``): the runs saved while they existed.

At its neutral value a removed key is dropped when a saved config is read, so the run loads,
compares equal, resumes as before and keeps its multirun folder; at another value its actor still
loads and evaluates, but continuing the run is refused in one line; on the command line the key
is unknown, as any other.
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_module

from code_torchrl.algorithms import ALGORITHMS
from code_torchrl.checkpoint import load_checkpoint, save_checkpoint
from code_torchrl.config import (
    REMOVED_OPTIONS,
    comparable,
    comparable_saved,
    config_diff,
    config_hash,
    describe_removed,
    removed_options_used,
    saved_config,
)
from code_torchrl.errors import ConfigError
from code_torchrl.evaluate import run_evaluation
from code_torchrl.runfolder import resolved
from code_torchrl.train import prepare, train
from code_torchrl.trained_actor import load_actor, load_learner
from test_algorithms import make_cfg
from test_eval import eval_cfg
from test_train import all_scalars

REPO = Path(__file__).resolve().parents[1]
NEUTRAL = {key: option.neutral for key, option in REMOVED_OPTIONS.items()}
LAST = "060361e"  # the last commit with the removed options


def compose_cfg(*overrides: str):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose("config", overrides=[*overrides, "run_dir=."])


def with_keys(config: dict, values: dict) -> dict:
    """``config`` (a saved, resolved one) with ``values`` (flat keys) set, as a run saved then held them."""
    out = {node: dict(value) if isinstance(value, dict) else value for node, value in config.items()}
    for key, value in values.items():
        node, _, leaf = key.partition(".")
        out[node][leaf] = value
    return out


def saved_then(algo: str, values: dict) -> dict:
    """The config a run of ``algo`` saved while the removed options existed, holding ``values``."""
    values = {k: v for k, v in values.items() if not k.startswith("algo.") or algo in REMOVED_OPTIONS[k].hashed_by}
    return with_keys(resolved(compose_cfg(f"algo={algo}"), "."), values)


def test_the_removed_keys_are_gone_from_every_schema_and_listed_in_the_docs():
    runs = (REPO / "docs" / "runs.md").read_text()
    removed = runs[runs.index("## Removed options"):]
    for name in ALGORITHMS:
        assert not set(REMOVED_OPTIONS) & set(comparable(compose_cfg(f"algo={name}"))), name
    for key, option in REMOVED_OPTIONS.items():  # one table row each: the key, why it went, the commit
        assert option.last_commit == LAST
        assert any(f"`{key}`" in line and option.last_commit in line for line in removed.splitlines()), key


@pytest.mark.parametrize("algo", ["code", "maddpg", "coma"])
def test_a_saved_config_with_a_removed_key_at_its_neutral_value_compares_equal(algo):
    plain = resolved(compose_cfg(f"algo={algo}"), ".")
    old = saved_then(algo, {**NEUTRAL, "train.retain_freed_memory": True})  # a budget key: any value
    assert removed_options_used(old) == {}
    assert comparable_saved(old) == comparable_saved(plain)
    assert config_diff(old, compose_cfg(f"algo={algo}")) == []
    cfg = saved_config(old)  # loads on today's schema
    assert "noise_correlation" not in cfg.exploration and "retain_freed_memory" not in cfg.train
    assert config_hash(old) == config_hash(compose_cfg(f"algo={algo}"))


def test_a_removed_key_the_hash_covered_keeps_its_neutral_value_in_it():
    assert config_hash(compose_cfg()) == "52a0aaac"  # tests/test_config_hash.py: the sweeps made before
    old = saved_then("code", {"algo.greedy_pull": 0.3})
    assert config_hash(old) != config_hash(compose_cfg())


def test_a_removed_key_at_another_value_is_kept_for_comparison_and_dropped_for_loading():
    old = saved_then("code", {"exploration.noise_correlation": 0.8, "algo.greedy_pull": 0.3})
    assert removed_options_used(old) == {"exploration.noise_correlation": 0.8, "algo.greedy_pull": 0.3}
    assert config_diff(old, compose_cfg()) == ["algo.greedy_pull: 0.3 -> '(absent)'",
                                               "exploration.noise_correlation: 0.8 -> '(absent)'"]
    assert describe_removed(removed_options_used(old)) == (
        f"exploration.noise_correlation=0.8 and algo.greedy_pull=0.3 (options removed after commit {LAST})")
    cfg = saved_config(old)
    assert "greedy_pull" not in cfg.algo and "noise_correlation" not in cfg.exploration


@pytest.mark.parametrize("override, message", [
    ("exploration.noise_correlation=0.5", "Could not override 'exploration.noise_correlation'. Key "
     f"'noise_correlation' not in 'ExplorationConfig' (an option removed after commit {LAST})"),
    ("algo.greedy_pull=0.3", f"algo.greedy_pull is not an option of algo=code (an option removed after commit {LAST}); "
     "its options: action_penalty, "),
    ("train.retain_freed_memory=true", "Could not override 'train.retain_freed_memory'. Key 'retain_freed_memory' "
     f"not in 'TrainConfig' (an option removed after commit {LAST})"),
])
def test_a_removed_key_on_the_command_line_is_an_unknown_key(tmp_path, override, message):
    proc = subprocess.run([sys.executable, "-m", "code_torchrl.train", override, f"hydra.run.dir={tmp_path}"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"code-train: error: {message}"), lines[0]
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ run folders saved with the keys
def rewrite_saved_config(run: Path, values: dict) -> None:
    """Set ``values`` in the run's checkpoint and config.yaml, as if the run had been made with them."""
    state = load_checkpoint(run / "checkpoint.pt")
    state["config"] = with_keys(state["config"], values)
    save_checkpoint(run / "checkpoint.pt", state)
    config = yaml.safe_load((run / "config.yaml").read_text())
    (run / "config.yaml").write_text(yaml.safe_dump(with_keys(config, values)))


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished 16-episode CoDe run (copied by each test)."""
    run = tmp_path_factory.mktemp("removed") / "run"
    train(make_cfg(run))
    return run


def test_a_run_saved_with_the_neutral_values_skips_and_resumes_as_before(finished, tmp_path):
    shutil.copytree(finished, tmp_path / "now")
    shutil.copytree(finished, tmp_path / "then")
    rewrite_saved_config(tmp_path / "then", {**NEUTRAL, "train.retain_freed_memory": True})
    assert prepare(make_cfg(tmp_path / "then"))["episodes"] == 16  # the same config: a finished run, skipped
    summaries = {name: train(make_cfg(tmp_path / name, "train.episodes=24", "train.resume=true"))
                 for name in ("now", "then")}
    assert summaries["then"]["episodes"] == 24
    assert summaries["then"]["eval"] == summaries["now"]["eval"]
    assert all_scalars(tmp_path / "then") == all_scalars(tmp_path / "now")


def test_a_run_that_used_a_removed_option_is_not_continued_but_its_actor_evaluates(finished, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    rewrite_saved_config(run, {"exploration.noise_correlation": 0.8})
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(ConfigError) as err:
        prepare(make_cfg(run, "train.episodes=24", "train.resume=true"))
    message = str(err.value)
    assert "\n" not in message and "cannot continue it" in message and "train.overwrite=true" in message
    assert f"exploration.noise_correlation=0.8 (an option removed after commit {LAST})" in message
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # nothing written

    actor, config = load_actor(run / "checkpoint.pt")
    reference, _ = load_actor(finished / "checkpoint.pt")
    assert config["exploration"]["noise_correlation"] == 0.8
    assert all(torch.equal(a, b) for a, b in zip(actor.state_dict().values(), reference.state_dict().values()))
    learner, cfg, _ = load_learner(run / "checkpoint.pt")  # on today's schema: the key is dropped
    assert "noise_correlation" not in cfg.exploration
    results = run_evaluation(eval_cfg(tmp_path / "eval", f"policies=[{run / 'checkpoint.pt'}]", "env=2u1o",
                                      "episodes=2"))
    (row,) = results["results"].values()
    assert 0.0 <= row["success_rate"] <= 1.0
