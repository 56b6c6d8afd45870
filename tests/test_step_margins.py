"""The step margins a centralised critic may see (``algo.critic_margins``) are the task's collisions."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from code_torchrl.algorithms import ExplorationConfig, TaskSpec, algo_config
from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.errors import ConfigError
from code_torchrl.models import CentralCritic, StepMarginFeatures

sys.path.insert(0, str(Path(__file__).parent))
from test_env_regression import random_state  # noqa: E402


@pytest.mark.parametrize("n, m", [(3, 2), (2, 1), (4, 0), (1, 3)])
def test_margins_decide_the_step_collision_and_its_distances(n, m):
    env = SwarmAvoidanceEnv(n_uavs=n, n_obstacles=m, batch_size=[1])
    rules, g = env.rules, torch.Generator().manual_seed(n * 10 + m)
    state = random_state(rules, n, m, 2, 512, g)
    action = 2.4 * torch.rand(512, n, generator=g) - 1.2  # beyond [-1, 1] too: the rules clamp
    _, result = rules.step(state, action)
    margins = rules.step_margins(rules.observe(state).state, action, m)  # [B, n, 2]
    assert margins.shape == (512, n, 2)
    assert torch.equal((margins < 0).flatten(1).any(1), result.collision)
    for column, distance, safe in ((0, result.min_dist_u2u, rules.d_v2v), (1, result.min_dist_u2o, rules.d_obs)):
        nearest = margins[..., column].amin(1) + safe
        met = distance < rules.no_pair
        torch.testing.assert_close(nearest[met], distance[met], atol=1e-3, rtol=0)
        assert bool((nearest[~met] >= rules.no_pair).all())


def test_margin_features_broadcast_and_carry_a_gradient():
    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, batch_size=[1])
    state = random_state(env.rules, 3, 2, 2, 8, torch.Generator().manual_seed(1))
    s = env.rules.observe(state).state  # [8, S]
    margins = StepMarginFeatures(env.rules, 3, 2)
    action = torch.zeros(8, 5, 3, requires_grad=True)  # five candidate joint actions per state
    out = margins(s[:, None], action)
    assert out.shape == (8, 5, 12)
    torch.testing.assert_close(out[:, 2], margins(s, action[:, 2].detach()))
    out.sum().backward()
    assert torch.isfinite(action.grad).all() and action.grad.abs().sum() > 0


def test_a_critic_with_margins_takes_them_with_the_action():
    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, batch_size=[1])
    obs_dim = 5 * 4 * 2
    critic = CentralCritic(3, obs_dim, env.state_dim, margins=StepMarginFeatures(env.rules, 3, 2))
    state = env.rules.observe(random_state(env.rules, 3, 2, 2, 4, torch.Generator().manual_seed(2))).state
    q = critic(state, torch.zeros(4, 3 * obs_dim), torch.rand(4, 3))
    assert q.shape == (4, 1)
    with pytest.raises(ValueError, match="pass state"):
        critic(None, torch.zeros(4, 3 * obs_dim), torch.rand(4, 3))
    with pytest.raises(ValueError, match="state branch"):
        CentralCritic(3, obs_dim, None, margins=StepMarginFeatures(env.rules, 3, 2))


def test_the_option_needs_the_swarm_task():
    env = SwarmAvoidanceEnv(n_uavs=2, n_obstacles=1, batch_size=[1])
    algo = algo_config({"name": "code", "critic_margins": True})
    learner = algo.build(TaskSpec.of(env), ExplorationConfig())
    assert learner.loss.value_network.members[0].margins is not None
    bare = TaskSpec(n_agents=2, obs_shape=(3, 4, 2), state_dim=17)
    with pytest.raises(ConfigError, match="algo.critic_margins=true needs the swarm env's rules"):
        algo.build(bare, ExplorationConfig())
