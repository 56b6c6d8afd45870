"""Checkpoints written before this layout (tests/data/legacy_checkpoints/README.md) still serve.

``load_actor`` rebuilds the very actor the old code returned, a run folder's saved flat
config compares equal to the same run's request, and the learner's state (critics under
their old parameter names) loads for a resume.
"""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from code_torchrl.algorithms import ExplorationConfig, TaskSpec, algo_config
from code_torchrl.checkpoint import load_checkpoint
from code_torchrl.config import comparable_saved, saved_config
from code_torchrl.environment import make_env
from code_torchrl.models import upgrade_central_critic_keys
from code_torchrl.trained_actor import load_actor

DATA = Path(__file__).parent / "data" / "legacy_checkpoints"
EXPECTED = torch.load(DATA / "expected_outputs.pt", weights_only=True)
NAMES = ["code_2u1o_format2", "vdn_2u1o_format2", "coma_2u1o_format2", "code_3u2o_format1"]
# The stored outputs were computed on one CPU; another CPU's BLAS (MKL picks kernels by the
# instruction set) sums the same float32 products in another order. The float32 forward pass
# differs from the float64 one by at most 3.5e-8 on these actors (outputs up to 0.5 in size,
# five GRU steps of width 8), so 1e-6 leaves 30x that for another summation order while
# staying 4000x below the smallest difference a wrongly loaded actor makes (COMA's best and
# last actors differ by 4.4e-3).
OUTPUT_ATOL = 1e-6


@pytest.mark.parametrize("which", ["best", "last"])
@pytest.mark.parametrize("name", NAMES)
def test_load_actor_rebuilds_the_actor_the_old_code_loaded(name, which):
    expected = EXPECTED[f"{name}/{which}"]
    before = torch.get_rng_state()
    actor, config = load_actor(DATA / f"{name}.pt", which=which)
    assert torch.equal(torch.get_rng_state(), before)  # the caller's RNG is untouched
    assert type(actor).__name__ == expected["type"] and not actor.training
    with torch.no_grad():
        output = actor.forward_sequence(expected["observation"])
    torch.testing.assert_close(output, expected["output"], atol=OUTPUT_ATOL, rtol=0)
    assert config["algo"]["name"] == name.split("_")[0]


@pytest.mark.parametrize("name", NAMES)
def test_a_saved_flat_config_is_read_on_its_algorithms_schema(name):
    saved = load_checkpoint(DATA / f"{name}.pt")["config"]
    cfg = saved_config(saved)
    flat = comparable_saved(saved)
    algo = algo_config(cfg.algo)
    assert algo.name == saved["algo"]["name"] and algo.hidden == 8
    assert not [key for key in flat if key.startswith("algo.") and not hasattr(algo, key[5:])]
    if algo.name == "vdn":  # keys of the other algorithms, saved by the flat schema, are dropped
        assert "algo.n_bins" not in flat and "algo.twin_critic" not in flat


@pytest.mark.parametrize("name", NAMES[:3])
def test_the_old_learner_state_loads_for_a_resume(name):
    state = load_checkpoint(DATA / f"{name}.pt")
    cfg = saved_config(state["config"])
    algo = algo_config(cfg.algo)
    learner = algo.build(TaskSpec.of(make_env(cfg, 1, 0)), ExplorationConfig(**cfg.exploration))
    learner.load_state_dict(state["learner"])
    loaded = learner.loss.state_dict()
    for key, value in upgrade_central_critic_keys(state["learner"]["loss"]).items():
        assert torch.equal(loaded[key], value), key
    assert float(learner.exploration.eps) == float(state["learner"]["exploration"]["eps"])


def test_the_output_tolerance_separates_the_actors_of_one_checkpoint():
    best, last = EXPECTED["coma_2u1o_format2/best"]["output"], EXPECTED["coma_2u1o_format2/last"]["output"]
    assert (best - last).abs().max() > 1000 * OUTPUT_ATOL


def test_old_critic_names_map_onto_the_branch_base():
    old = {"v.members.0.state_branch.weight": 1, "v.members.0.obs_branch.weight": 2,
           "v.members.0.action_branch.bias": 3, "w.obs_branch.weight": 4, "w.action_branch.weight": 5,
           "x.joint.weight": 6}
    assert upgrade_central_critic_keys(old) == {
        "v.members.0.branches.0.weight": 1, "v.members.0.branches.1.weight": 2, "v.members.0.branches.2.bias": 3,
        "w.branches.0.weight": 4, "w.branches.1.weight": 5, "x.joint.weight": 6}
