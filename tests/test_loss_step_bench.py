"""bench/loss_step.py times the application's networks for every registered algorithm (``--networks app``)."""
from __future__ import annotations

import argparse

import pytest
import torch

from _bench import load_bench
from code_torchrl.algorithms import ALGORITHMS

bench = load_bench("loss_step")


def args(**kw) -> argparse.Namespace:
    base = dict(samples=2, permutations=2, bins=5, actor_update="dpg", exact=False, baseline="counterfactual",
                networks="app")
    return argparse.Namespace(**{**base, **kw})


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_registered_algorithm_times_as_code_train_builds_it(name):
    n, m = 3, 2
    V, S = n + m, 6 * n + 4 * m
    loss = bench.make_loss(name, n, V, S, args())
    config = ALGORITHMS[name]()
    if getattr(config, "twin_critic", False):  # TD3's pair, as code-train builds it by default
        assert type(loss.value_network).__name__ == "CriticEnsemble"
    td = bench.synthetic_batch(2, 4, n, V, S, torch.device("cpu"), n_bins=5)
    assert bench.time_update(loss, td, 1, torch.device("cpu")) > 0


def test_the_paper_networks_stay_the_default_of_the_published_tables():
    loss = bench.make_loss("code", 3, 5, 26, args(networks="paper"))
    assert type(loss.value_network).__name__ == "CentralCritic"  # one critic, not TD3's pair
