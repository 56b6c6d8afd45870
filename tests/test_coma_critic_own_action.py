"""COMA's critic with the agent's own bin as an input (``algo.critic_own_action=input``).

The per-bin heads of pymarl's critic are each regressed only on the steps that took their bin,
so on small on-policy batches every bin's level carries its own sampling error, the same in all
states; the advantage hands that error to the actor as a preference for some bins everywhere.
"""
import pytest
import torch
from torch import nn

from code_torchrl.algorithms import algo_config
from code_torchrl.errors import ConfigError
from code_torchrl.models import COMA_OWN_ACTIONS, ComaCritic, heading_bins

N, U, D, S = 2, 11, 6, 4


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def test_default_is_pymarls_per_bin_heads():
    critic = ComaCritic(N, D, S, U)
    assert critic.own_action == "heads" and critic.out.out_features == U
    assert COMA_OWN_ACTIONS == ("heads", "input")
    with pytest.raises(ValueError, match="own_action='bins' is invalid; allowed: heads | input"):
        ComaCritic(N, D, S, U, own_action="bins")
    with pytest.raises(ConfigError, match="algo.critic_own_action='x' is invalid; allowed: heads | input"):
        algo_config({"name": "coma", "critic_own_action": "x"}).check()


def test_input_critic_is_one_network_evaluated_at_every_bin_centre():
    critic = ComaCritic(N, D, S, U, own_action="input")
    assert critic.out.out_features == 1
    index = torch.tensor([[3, 8], [0, 10], [5, 5]])
    others, agent = critic.action_inputs(index)
    state, obs = torch.randn(3, 1, S), torch.randn(3, 1, N * D)
    q = critic(state, obs, others, agent)
    assert q.shape == (3, N, U)
    bins = heading_bins(U)
    for u in (0, 4, 10):
        a = torch.cat([others, agent.expand(3, N, N), bins[u].expand(3, N, 1)], -1)
        torch.testing.assert_close(q[..., u], critic.branches_forward(state, obs, a).squeeze(-1))
    # agent i's own choice does not enter its row; the other agent's does
    changed = index.clone()
    changed[:, 0] = 7
    q2 = critic(state, obs, *critic.action_inputs(changed))
    torch.testing.assert_close(q2[:, 0], q[:, 0])
    assert not torch.allclose(q2[:, 1], q[:, 1])
    with torch.no_grad():  # the critics' cache-sized no-grad path gives the same values
        torch.testing.assert_close(critic(state, obs, others, agent), q)


def _fit_on_taken_bins(critic: nn.Module, truth: torch.Tensor, batches: int) -> torch.Tensor:
    """Regress ``critic`` on noisy returns of the bin each agent took, as COMA's learner does: a
    fresh batch of about 8 short episodes' steps, 8 passes over it, then the next; returns the
    critic's state-averaged per-bin offsets on a large fresh batch."""
    gen = torch.Generator().manual_seed(1)
    opt = torch.optim.Adam(critic.parameters(), lr=1e-3)

    def draw(B):
        state = torch.randn(B, S, generator=gen)
        obs = torch.randn(B, N * D, generator=gen)
        index = torch.randint(0, U, (B, N), generator=gen)
        value = state[:, :1]  # V(s): what the returns mostly depend on
        target = value + truth[index] + 5.0 * torch.randn(B, N, generator=gen)
        return state, obs, index, target

    for _ in range(batches):
        state, obs, index, target = draw(128)
        for _ in range(8):
            q = critic(state.unsqueeze(-2), obs.unsqueeze(-2), *critic.action_inputs(index))
            loss = (q.gather(-1, index.unsqueeze(-1)).squeeze(-1) - target).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    state, obs, index, _ = draw(512)
    with torch.no_grad():
        q = critic(state.unsqueeze(-2), obs.unsqueeze(-2), *critic.action_inputs(index))
    return (q - q.mean(-1, keepdim=True)).mean((0, 1))


def test_input_critic_does_not_hand_per_bin_sampling_error_to_every_state():
    """A smooth per-bin effect (straight best, sharp turns worst) under returns with noise 5 and
    COMA's on-policy passes: the heads' state-averaged per-bin offsets jump from bin to bin with
    their own sampling error (what the actor then prefers in every state); the bin-input
    critic's stay smooth and closer to the effect."""
    bins = heading_bins(U)
    truth = 0.25 - 0.5 * bins.abs()
    truth = truth - truth.mean()
    heads = _fit_on_taken_bins(ComaCritic(N, D, S, U, own_action="heads"), truth, 40)
    torch.manual_seed(0)
    shared = _fit_on_taken_bins(ComaCritic(N, D, S, U, own_action="input"), truth, 40)

    def jagged(x):
        return (x[1:] - x[:-1]).abs().mean()

    assert jagged(heads) > 2 * jagged(truth)
    assert jagged(shared) < 0.5 * jagged(heads)
    assert (shared - truth).abs().mean() < (heads - truth).abs().mean()
