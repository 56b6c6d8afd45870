"""Tests of the comparison algorithms' networks: categorical actor, its exploration, critics."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from code_torchrl.models import (
    AgentCritic,
    CategoricalExploration,
    CategoricalGRUActor,
    ComaCritic,
    ShapleyCritic,
    heading_bins,
    make_policy,
)

N, V, U = 3, 5, 11
OBS = (V, 4, 2)
D, S = V * 8, 26


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def test_heading_bins_contain_straight_ahead():
    bins = heading_bins(11)
    assert bins[0] == -1 and bins[-1] == 1 and (bins == 0).sum() == 1
    assert not (heading_bins(10) == 0).any()  # why 10 bins were not used
    with pytest.raises(ValueError):
        heading_bins(1)


def test_categorical_actor_and_exploration_write_bin_centres():
    actor = CategoricalGRUActor(OBS, N, U)
    expl = CategoricalExploration(actor.bins, eps_init=0.5, eps_end=0.01, annealing_episodes=10)
    policy = make_policy(actor, expl)
    td = TensorDict({("agents", "observation"): torch.randn(6, N, *OBS)}, batch_size=[6])
    out = policy(td.clone())
    idx = out["agents", "action_index"]
    assert out["agents", "logits"].shape == (6, N, U) and idx.shape == (6, N, 1) and idx.dtype == torch.long
    torch.testing.assert_close(out["agents", "action"], actor.bins[idx])
    torch.testing.assert_close(out["epsilon"], torch.full((6, 1), 0.5))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = policy(td.clone())
    torch.testing.assert_close(greedy["agents", "action_index"], greedy["agents", "logits"].argmax(-1, keepdim=True))
    assert float(greedy["epsilon"].abs().sum()) == 0
    # the evaluation policy of a categorical actor is greedy even under RANDOM
    torch.testing.assert_close(make_policy(actor)(td.clone())["agents", "action_index"],
                               greedy["agents", "action_index"])
    expl.step(10)
    assert abs(float(expl.eps) - 0.01) < 1e-6


def test_exploration_samples_the_mixed_policy():
    logits = torch.zeros(1, 1, U)
    logits[..., 3] = 50.0  # pi puts all mass on bin 3
    expl = CategoricalExploration(heading_bins(U), eps_init=0.5, eps_end=0.5, annealing_episodes=1)
    td = TensorDict({("agents", "logits"): logits.expand(20000, 1, U)}, batch_size=[20000])
    idx = expl(td)["agents", "action_index"].flatten()
    freq = torch.bincount(idx, minlength=U).float() / idx.numel()
    expected = torch.full((U,), 0.5 / U)
    expected[3] += 0.5
    torch.testing.assert_close(freq, expected, atol=0.015, rtol=0)


def test_agent_critic_sees_only_its_own_agent():
    critic = AgentCritic(N, D)
    o, a = torch.randn(4, N, D), torch.rand(4, N) * 2 - 1
    q = critic(o, a)
    assert q.shape == (4, N)
    o2, a2 = o.clone(), a.clone()
    o2[:, 1], a2[:, 1] = torch.randn(4, D), -a[:, 1]
    q2 = critic(o2, a2)
    torch.testing.assert_close(q2[:, [0, 2]], q[:, [0, 2]])
    assert not torch.allclose(q2[:, 1], q[:, 1])
    # shared parameters, told apart by the agent id
    same = critic(o[:, :1].expand(4, N, D), a[:, :1].expand(4, N))
    assert not torch.allclose(same[:, 0], same[:, 1])


def test_shapley_critic_masks_and_ids():
    critic = ShapleyCritic(N, D, S)
    s, o = torch.randn(S), torch.randn(N * D)
    a = torch.tensor([0.3, -0.2, 0.7])
    m = torch.tensor([1.0, 0.0, 1.0])
    agent = torch.eye(N)
    q = critic(s, o, a, m, agent[0])
    # an agent outside the coalition is action 0 and mask 0, whatever its replayed action
    torch.testing.assert_close(q, critic(s, o, a * m, m, agent[0]))
    assert not torch.allclose(q, critic(s, o, a * m, torch.ones(N), agent[0]))
    assert not torch.allclose(q, critic(s, o, a, m, agent[2]))
    batched = critic(s[None, None], o[None, None], a[None, None], m.expand(4, 1, N), agent.expand(4, N, N))
    assert batched.shape == (4, N, 1)
    torch.testing.assert_close(batched[1, 2], critic(s, o, a, m, agent[2]))


def test_coma_critic_inputs_hide_the_own_action():
    critic = ComaCritic(N, D, S, U)
    index = torch.tensor([[2, 7, 10]])
    others, agent = critic.action_inputs(index)
    assert others.shape == (1, N, N * U) and agent.shape == (N, N)
    rows = others.reshape(1, N, N, U)
    for i in range(N):
        for j in range(N):
            expected = torch.zeros(U) if i == j else torch.nn.functional.one_hot(index[0, j], U).float()
            torch.testing.assert_close(rows[0, i, j], expected)
    q = critic(torch.randn(1, 1, S), torch.randn(1, 1, N * D), others, agent)
    assert q.shape == (1, N, U)
    # agent i's own choice does not enter its row
    changed = index.clone()
    changed[0, 0] = 5
    q2 = critic.forward(torch.zeros(1, 1, S), torch.zeros(1, 1, N * D), *critic.action_inputs(changed))
    q1 = critic.forward(torch.zeros(1, 1, S), torch.zeros(1, 1, N * D), others, agent)
    torch.testing.assert_close(q2[0, 0], q1[0, 0])
    assert not torch.allclose(q2[0, 1], q1[0, 1])
