"""Tests of the GRU actor, the exploration module and the centralised critic."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from code_torchrl.models import CentralCritic, EpsilonMixExploration, GRUActor, make_policy

N, V, H = 3, 5, 32
OBS = (V, 4, 2)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def step_by_step(actor, obs, is_init):
    """Runs the actor in step mode over [E, T, n, ...], carrying the hidden state by hand."""
    E, T = obs.shape[:2]
    hidden = torch.zeros(E, N, H)
    locs = []
    for t in range(T):
        td = TensorDict(
            {("agents", "observation"): obs[:, t], ("agents", "rnn_hidden"): hidden, "is_init": is_init[:, t]},
            batch_size=[E],
        )
        td = actor(td)
        locs.append(td["agents", "loc"])
        hidden = td["next", "agents", "rnn_hidden"]
    return torch.stack(locs, 1)


def test_step_equals_sequence():
    actor = GRUActor(OBS, N)
    E, T = 4, 9
    obs = torch.randn(E, T, N, *OBS)
    is_init = torch.zeros(E, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    seq = actor.forward_sequence(obs, is_init)
    assert seq.shape == (E, T, N, 1)
    torch.testing.assert_close(step_by_step(actor, obs, is_init), seq, atol=1e-5, rtol=0)
    # the tensordict recurrent mode gives the same
    td = TensorDict({("agents", "observation"): obs, "is_init": is_init}, batch_size=[E, T])
    with set_recurrent_mode(True):
        out = actor(td)
    torch.testing.assert_close(out["agents", "loc"], seq)
    assert out["next", "agents", "rnn_hidden"].shape == (E, T, N, H)
    assert seq.abs().max() <= 1


def test_mid_sequence_reset_matches_fresh_start():
    actor = GRUActor(OBS, N)
    E, T, r = 3, 8, 5
    obs = torch.randn(E, T, N, *OBS)
    is_init = torch.zeros(E, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, r] = True
    seq = actor.forward_sequence(obs, is_init)
    torch.testing.assert_close(step_by_step(actor, obs, is_init), seq, atol=1e-5, rtol=0)
    fresh = actor.forward_sequence(obs[1:2, r:])
    torch.testing.assert_close(seq[1:2, r:], fresh, atol=1e-6, rtol=0)
    assert not torch.allclose(seq[1:2, r:], actor.forward_sequence(obs[1:2])[:, r:])
    # per-agent is_init: reset only agent 2 of episode 0 at step 3
    per_agent = is_init.unsqueeze(-2).expand(E, T, N, 1).clone()
    per_agent[0, 3, 2] = True
    seq2 = actor.forward_sequence(obs, per_agent)
    torch.testing.assert_close(seq2[0, :, :2], seq[0, :, :2])
    torch.testing.assert_close(seq2[0, 3:, 2:], actor.forward_sequence(obs[0:1, 3:, 2:3])[0], atol=1e-6, rtol=0)


def test_step_mode_resets_hidden_at_is_init():
    actor = GRUActor(OBS, N)
    obs = torch.randn(2, N, *OBS)
    hidden = torch.randn(2, N, H)
    td = TensorDict(
        {("agents", "observation"): obs, ("agents", "rnn_hidden"): hidden, "is_init": torch.tensor([[True], [False]])},
        batch_size=[2],
    )
    out = actor(td.clone())
    zero = actor(td.clone().set(("agents", "rnn_hidden"), torch.zeros(2, N, H)))
    torch.testing.assert_close(out["agents", "loc"][0], zero["agents", "loc"][0])
    assert not torch.allclose(out["agents", "loc"][1], zero["agents", "loc"][1])


@pytest.mark.parametrize("lead", [(), (5,), (2, 3)])
def test_actor_shapes_any_leading_dims(lead):
    actor = GRUActor(OBS, N)
    td = TensorDict({("agents", "observation"): torch.randn(*lead, N, *OBS)}, batch_size=lead)
    out = actor(td)
    assert out["agents", "loc"].shape == (*lead, N, 1)
    assert out["next", "agents", "rnn_hidden"].shape == (*lead, N, H)
    if lead:
        with set_recurrent_mode(True):
            out = actor(td.clone())
        assert out["agents", "loc"].shape == (*lead, N, 1)


def test_agents_share_parameters():
    actor = GRUActor(OBS, N)
    one = torch.randn(6, 1, *OBS)
    obs = one.expand(6, N, *OBS).unsqueeze(0)
    loc = actor.forward_sequence(obs)
    torch.testing.assert_close(loc[..., 0, :], loc[..., 2, :])


def test_critic_shapes_broadcast_and_concat_equivalence():
    S, D = 26, V * 8
    critic = CentralCritic(N, D, S)
    E, T, C = 2, 4, 6
    s, o = torch.randn(E, T, S), torch.randn(E, T, N * D)
    a, m = torch.rand(E, T, C, N) * 2 - 1, (torch.rand(E, T, C, N) > 0.5).float()
    q = critic(s.unsqueeze(-2), o.unsqueeze(-2), a, m)
    assert q.shape == (E, T, C, 1)
    q_ref = critic(s.unsqueeze(-2).expand(E, T, C, S), o.unsqueeze(-2).expand(E, T, C, N * D), a, m)
    torch.testing.assert_close(q, q_ref)
    # explicit concat-then-Linear reference of the architecture
    state_branch, obs_branch, action_branch = critic.branches
    h = torch.cat([torch.relu(state_branch(s)), torch.relu(obs_branch(o)),
                   torch.relu(action_branch(torch.cat([a[:, :, 0], m[:, :, 0]], -1)))], -1)
    ref = critic.out(torch.relu(critic.joint(h)))
    torch.testing.assert_close(q[:, :, 0], ref, atol=1e-6, rtol=1e-5)
    # the mask bit matters even when the action is 0
    z = torch.zeros(N)
    assert not torch.allclose(critic(s[0, 0], o[0, 0], z, torch.ones(N)), critic(s[0, 0], o[0, 0], z, torch.zeros(N)))


def test_deeper_critic_adds_hidden_layers_and_still_broadcasts():
    S, D = 26, V * 8
    critic = CentralCritic(N, D, S, hidden_size=16, depth=3)
    assert len(critic.deeper) == 2 and critic.deeper[0].in_features == 16
    s, o = torch.randn(2, 5, S), torch.randn(2, 5, N * D)
    a, m = torch.rand(2, 5, 4, N) * 2 - 1, torch.ones(2, 5, 4, N)
    with torch.no_grad():
        q = critic(s.unsqueeze(-2), o.unsqueeze(-2), a, m)
        state_branch, obs_branch, action_branch = critic.branches
        h = torch.cat([torch.relu(state_branch(s)), torch.relu(obs_branch(o)),
                       torch.relu(action_branch(torch.cat([a[:, :, 1], m[:, :, 1]], -1)))], -1)
        h = torch.relu(critic.joint(h))
        for layer in critic.deeper:
            h = torch.relu(layer(h))
    torch.testing.assert_close(q[:, :, 1], critic.out(h), atol=1e-6, rtol=1e-5)
    with pytest.raises(ValueError, match="depth=0"):
        CentralCritic(N, D, S, depth=0)


def test_critic_without_state():
    critic = CentralCritic(N, 8, None)
    assert len(critic.branches) == 2 and critic.joint.in_features == 64
    assert critic(None, torch.randn(7, N * 8), torch.zeros(7, N)).shape == (7, 1)


def test_exploration_modes_and_annealing():
    expl = EpsilonMixExploration(eps_init=1.0, eps_end=0.1, annealing_episodes=10)
    td = TensorDict({("agents", "loc"): torch.full((4, N, 1), 0.5)}, batch_size=[4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(expl(td.clone())["agents", "action"], td["agents", "loc"])
    a = expl(td.clone())["agents", "action"]
    assert not torch.allclose(a, td["agents", "loc"]) and a.abs().max() <= 1
    expl.step(5)
    assert expl.eps.item() == pytest.approx(0.1**0.5)
    expl.step(100)
    assert expl.eps.item() == pytest.approx(0.1)


class _ToySwarmEnv(EnvBase):
    """Minimal multi-agent env with the project's key layout (observations are random)."""

    def __init__(self, batch=2, horizon=4):
        super().__init__(batch_size=torch.Size([batch]))
        self.horizon = horizon
        self.observation_spec = Composite(
            agents=Composite(observation=Unbounded((batch, N, *OBS)), shape=(batch, N)), shape=(batch,)
        )
        self.action_spec = Composite(
            agents=Composite(action=Bounded(-1, 1, (batch, N, 1)), shape=(batch, N)), shape=(batch,)
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((batch, N, 1)), shape=(batch, N)), shape=(batch,)
        )
        self.count = torch.zeros(batch, 1, dtype=torch.long)

    def _reset(self, td):
        B = self.batch_size[0]
        self.count.zero_()
        agents = TensorDict({"observation": torch.randn(B, N, *OBS)}, batch_size=[B, N])
        return TensorDict(
            {"agents": agents, "done": torch.zeros(B, 1, dtype=torch.bool),
             "terminated": torch.zeros(B, 1, dtype=torch.bool)},
            batch_size=self.batch_size,
        )

    def _step(self, td):
        B = self.batch_size[0]
        self.count += 1
        done = self.count >= self.horizon
        agents = TensorDict(
            {"observation": torch.randn(B, N, *OBS), "reward": torch.zeros(B, N, 1)}, batch_size=[B, N]
        )
        return TensorDict(
            {"agents": agents, "done": done.clone(), "terminated": done.clone()},
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        return seed


def test_collector_carries_hidden_state():
    from torchrl.collectors import Collector
    from torchrl.envs.utils import check_env_specs

    actor = GRUActor(OBS, N)
    env = TransformedEnv(_ToySwarmEnv(batch=2, horizon=4), Compose(InitTracker(), actor.make_primer()))
    check_env_specs(env)
    assert env.reset()["agents", "rnn_hidden"].abs().sum() == 0
    policy = make_policy(actor, EpsilonMixExploration())
    collector = Collector(env, policy, frames_per_batch=12, total_frames=12)
    data = next(iter(collector))
    collector.shutdown()
    data = data.reshape(2, -1)  # [B, T], env batch first
    h, h_next = data["agents", "rnn_hidden"], data["next", "agents", "rnn_hidden"]
    init = data["is_init"].squeeze(-1)
    assert init[:, 0].all() and init[:, 4].all() and not init[:, 1:4].any()
    # hidden carried from step to step within an episode, zero at each reset
    torch.testing.assert_close(h[:, 1:4], h_next[:, 0:3])
    assert h[:, 0].abs().sum() == 0 and h[:, 4].abs().sum() == 0
    # the step-by-step collector outputs equal the sequence-mode outputs per episode
    with torch.no_grad():
        for e in range(2):
            for start in (0, 4):
                seg = data[e, start : start + 4]
                seq = actor.forward_sequence(seg["agents", "observation"].unsqueeze(0))[0]
                torch.testing.assert_close(seg["agents", "loc"], seq, atol=1e-5, rtol=0)
