"""Exploration for large swarms: noise on a share of the UAVs, drawn per episode."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from code_torchrl.config import validate
from code_torchrl.errors import ConfigError
from code_torchrl.models import EpsilonMixExploration
from code_torchrl.train import Trainer
from test_algorithms import make_cfg

B, N = 4096, 5


def _td(loc: torch.Tensor, is_init: bool | torch.Tensor) -> TensorDict:
    init = torch.full((loc.shape[0], 1), is_init) if isinstance(is_init, bool) else is_init
    return TensorDict({("agents", "loc"): loc, "is_init": init}, batch_size=[loc.shape[0]])


def _explore(**options) -> EpsilonMixExploration:
    # eps = 1: the action is the noise alone, so its statistics can be read off the actions
    return EpsilonMixExploration(eps_init=1.0, eps_end=1.0, noise_std=0.3, **options)


def test_the_default_draws_what_the_paper_form_always_drew():
    loc = torch.rand(B, N, 1) * 2 - 1
    module = EpsilonMixExploration(eps_init=0.6, eps_end=0.1, noise_std=0.5)
    torch.manual_seed(7)
    got = [module(_td(loc, t == 0))["agents", "action"] for t in range(3)]
    torch.manual_seed(7)
    eps = module.eps  # the paper form as the module computed it before the options existed
    want = [(loc * (1 - eps) + torch.randn_like(loc) * 0.5 * eps).clamp(-1, 1) for _ in range(3)]
    for a, b in zip(got, want):
        assert torch.equal(a, b)


def test_a_share_of_the_uavs_explores_for_a_whole_episode():
    module = _explore(agent_fraction=0.25)
    loc = torch.full((B, N, 1), 0.2)
    torch.manual_seed(0)
    first = module(_td(loc, True))["agents", "action"]
    explorers = first != loc
    assert abs(explorers.float().mean().item() - 0.25) < 0.02
    for _ in range(3):  # within the episode: the same UAVs explore, the others fly pi(o) exactly
        action = module(_td(loc, False))["agents", "action"]
        assert torch.equal(action != loc, explorers)
        assert torch.equal(action[~explorers], loc[~explorers])
    starts = torch.zeros(B, 1, dtype=torch.bool)
    starts[: B // 2] = True  # half the environments begin a new episode: only they draw anew
    action = module(_td(loc, starts))["agents", "action"]
    assert torch.equal(action[B // 2:] != loc[B // 2:], explorers[B // 2:])
    assert not torch.equal(action[: B // 2] != loc[: B // 2], explorers[: B // 2])


def test_a_new_batch_shape_starts_every_row_afresh():
    module = _explore(agent_fraction=0.5)
    torch.manual_seed(0)
    module(_td(torch.zeros(8, N, 1), False))
    action = module(_td(torch.zeros(3, 2, 1), False))["agents", "action"]  # another env batch: no stale state
    assert action.shape == (3, 2, 1)


def test_no_noise_outside_exploration():
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    module = _explore(agent_fraction=0.5)
    loc = torch.rand(16, N, 1)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(module(_td(loc, True))["agents", "action"], loc)


@pytest.mark.parametrize("key, value, allowed", [
    ("agent_fraction", 0.0, "a float in (0, 1]"), ("agent_fraction", 1.5, "a float in (0, 1]"),
])
def test_bad_values_are_refused_in_one_line(key, value, allowed):
    with pytest.raises(ConfigError, match=rf"^exploration.{key}={value} is invalid; allowed: {re_escape(allowed)}$"):
        validate(make_cfg(".", f"exploration.{key}={value}"))
    with pytest.raises(ValueError, match=rf"^{key}={value} is invalid"):
        EpsilonMixExploration(**{key: value})


@pytest.mark.parametrize("algo", ["coma", "mappo", "ippo"])
def test_learners_that_explore_by_their_policy_refuse_the_option(algo):
    with pytest.raises(ConfigError,
                       match=rf"^exploration.agent_fraction=0.5 is invalid; allowed: 1.0 with algo={algo}"):
        validate(make_cfg(".", f"algo={algo}", "exploration.agent_fraction=0.5"))


def test_a_run_trains_with_the_option(tmp_path):
    trainer = Trainer(make_cfg(tmp_path, "exploration.agent_fraction=0.5"))
    assert trainer.learner.exploration.agent_fraction == 0.5
    summary = trainer.run()
    assert summary["episodes"] == 16 and summary["updates"] > 0 and math.isfinite(summary["eval"]["success_rate"])


def re_escape(text: str) -> str:
    import re

    return re.escape(text)
