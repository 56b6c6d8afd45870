"""Every shipped experiment config expands to a valid grid whose runs write distinct folders.

Composes each job of a sweep exactly as ``code-train -m +experiment=NAME`` would (the
sweeper's grid, one override set per job) and checks it against the schema without
training anything, so a typo in an experiment file or two jobs sharing a run folder (a
finished run would then be skipped as if it were the other one) fails here, not hours
into a sweep.
"""
from __future__ import annotations

import itertools
from importlib import resources

import pytest
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

import code_torchrl.train  # noqa: F401  (registers the structured configs)
from code_torchrl.config import validate

EXPERIMENTS = sorted(p.name.removesuffix(".yaml")
                     for p in resources.files("code_torchrl.conf").joinpath("experiment").iterdir()
                     if p.name.endswith(".yaml"))


def grid(experiment: str) -> list[list[str]]:
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        base = compose("config", overrides=[f"+experiment={experiment}"], return_hydra_config=True)
    params = OmegaConf.to_container(base.hydra.sweeper.params)
    keys = list(params)
    values = [str(params[k]).split(",") for k in keys]
    return [[f"{k}={v}" for k, v in zip(keys, combo)] for combo in itertools.product(*values)]


def test_experiments_are_found():
    assert {"table1", "beyond", "code_targets", "compare_2u1o"} <= set(EXPERIMENTS)


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_job_composes_validates_and_has_its_own_folder(experiment):
    jobs = grid(experiment)
    assert len(jobs) > 1
    folders = []
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        for overrides in jobs:
            cfg = compose("config", overrides=[f"+experiment={experiment}", *overrides], return_hydra_config=True)
            validate(cfg)
            folders.append(f"{cfg.hydra.sweep.dir}/{cfg.hydra.sweep.subdir}")
    assert len(set(folders)) == len(folders), f"{experiment}: jobs share a run folder"


def test_table1_is_the_papers_grid():
    jobs = grid("table1")
    assert len(jobs) == 6 * 2 * 2 * 3
    algos = {o.split("=")[1] for job in jobs for o in job if o.startswith("algo=")}
    assert algos == {"code", "naive_default", "vdn", "coma", "shapley", "iql"}


def test_the_comparison_covers_every_registered_algorithm_on_equal_terms():
    from code_torchrl.algorithms import ALGORITHMS
    jobs = grid("comparison")
    algos = {o.split("=")[1] for job in jobs for o in job if o.startswith("algo=")}
    assert algos == set(ALGORITHMS) and len(jobs) == len(ALGORITHMS) * 2 * 2 * 3
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfgs = [compose("config", overrides=["+experiment=comparison", f"algo={a}"]) for a in sorted(algos)]
    for cfg in cfgs:  # one objective, one budget, the shared tuning, no shield, for everyone
        assert cfg.env.timeout == "terminate" and cfg.env.absorbing_success and not cfg.train.shield
        assert (cfg.train.episodes, cfg.exploration.anneal_episodes) == (3000, 2000)
        assert (cfg.algo.grad_clip, cfg.algo.features) == (10.0, "ego")
