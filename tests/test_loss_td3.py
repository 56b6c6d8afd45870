"""TD3's stabilisers on CoDeLoss: a target actor, twin critics and target-policy smoothing."""

import pytest
import torch
from torchrl.objectives import SoftUpdate

from code_torchrl.losses import CoDeLoss, MADDPGLoss, td_target
from code_torchrl.models import CentralCritic, CriticEnsemble, GRUActor
from test_loss_code import OBS, S, V, make_batch

pytestmark = pytest.mark.usefixtures("seeded_quiet_losses")


def _loss(n=3, twin=False, cls=CoDeLoss, **kw):
    torch.manual_seed(1)
    actor = GRUActor(OBS, n)
    critics = [CentralCritic(n, V * 8, S) for _ in range(2 if twin else 1)]
    critic = CriticEnsemble(critics) if twin else critics[0]
    if cls is CoDeLoss:
        kw.setdefault("actor_update", "dpg")
    return cls(actor, critic, n_agents=n, **kw), actor, critics


def test_target_actor_is_kept_and_soft_updated():
    loss, actor, _ = _loss(target_actor=True)
    target = loss.target_actor_network_params.clone()
    assert set(target.keys(True, True)) == set(loss.actor_network_params.keys(True, True))
    out = loss(make_batch())
    (out["loss_actor"] + out["loss_value"]).backward()
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            p.add_(1.0)
    SoftUpdate(loss, tau=0.5).step()
    moved = [(a - b).abs().max() for a, b in zip(loss.target_actor_network_params.values(True, True),
                                                  target.values(True, True))]
    assert all(float(m) > 0.1 for m in moved)  # half of the +1 shift reached the target actor


def test_next_action_comes_from_the_target_actor():
    """With a target actor, shifting the online actor leaves the TD target unchanged."""
    batch = make_batch()
    loss, _, _ = _loss(target_actor=True)
    before = loss(batch)["td_error"]
    with torch.no_grad():  # perturb only the online actor: only q_tot's inputs of the actor change
        for p in loss.actor_network_params.values(True, True):
            p.mul_(3.0)
    after = loss(batch)["td_error"]
    assert torch.equal(before, after)
    plain, _, _ = _loss(target_actor=False)
    first = plain(batch)["td_error"]
    with torch.no_grad():
        for p in plain.actor_network_params.values(True, True):
            p.mul_(3.0)
    assert not torch.equal(first, plain(batch)["td_error"])


def test_twin_critics_fit_the_minimum_of_the_two_targets():
    batch = make_batch()
    loss, _, (c1, c2) = _loss(twin=True, baseline="default_action")
    out = loss(batch)
    ep = loss.episode_batch(batch)
    c = ep.compact()
    loc_all = loss.actor_rollout(ep).detach()
    next_loc = ep.valid(loc_all[:, 1:])
    obs, nobs = c.joint_observation(), c.joint_next_observation()
    tgt = loss.target_value_network_params
    with tgt.to_module(loss.value_network):
        qn = torch.minimum(c1(c.next_state, nobs, next_loc), c2(c.next_state, nobs, next_loc)).squeeze(-1)
    y = td_target(c.reward, c.terminated, qn, loss.gamma)
    q1, q2 = c1(c.state, obs, c.action).squeeze(-1), c2(c.state, obs, c.action).squeeze(-1)
    want = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    torch.testing.assert_close(out["loss_value"], want)
    torch.testing.assert_close(out["q_tot"], q1.mean())
    out["loss_value"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.value_network_params.values(True, True))


def test_target_smoothing_noise_is_clipped_and_in_the_action_box():
    loss, _, _ = _loss(cls=MADDPGLoss, target_noise=5.0, target_noise_clip=0.3)
    batch = loss.checked_batch(make_batch(), scalar_actions=False)
    c, _, next_loc = loss.compact_with_actor(batch)
    noisy = loss._next_actions(batch, next_loc)
    assert float((noisy - next_loc).abs().max()) <= 0.3 + 1e-6
    assert float(noisy.abs().max()) <= 1.0
    assert not torch.equal(noisy, next_loc)


@pytest.mark.parametrize("kw,bad", [({"target_noise": -0.1}, "target_noise=-0.1"),
                                    ({"target_noise_clip": 0.0}, "target_noise_clip=0.0")])
def test_bad_td3_options_are_one_line_errors(kw, bad):
    with pytest.raises(ValueError, match=bad):
        _loss(**kw)


def test_baseline_every_k_keeps_the_dpg_gradient_and_the_counter_resumes():
    batch = make_batch()
    grads = []
    for every in (1, 3):
        loss, actor, _ = _loss(baseline_every=every)
        for call in range(3):
            out = loss(batch)
            assert ("baseline" in out.keys()) == (call % every == 0)
        loss.zero_grad()
        loss(batch)["loss_actor"].backward()
        grads.append([p.grad.clone() for p in loss.actor_network_params.values(True, True)])
    for g1, g3 in zip(*grads):
        torch.testing.assert_close(g1, g3)
    state = loss.state_dict()
    assert int(state["forward_calls"]) == 4
    fresh, _, _ = _loss(baseline_every=3)
    del state["forward_calls"]  # a checkpoint from before the counter loads with it at 0
    fresh.load_state_dict(state)
    assert int(fresh.forward_calls) == 0


def test_baseline_every_needs_dpg():
    with pytest.raises(ValueError, match="baseline_every=2 is invalid with actor_update='stochastic'"):
        _loss(baseline_every=2, actor_update="stochastic")


def test_lambda_returns_follow_each_episode():
    """lambda = 1: the discounted return of the replayed rewards, bootstrapped only where an episode was cut."""
    batch = make_batch()
    loss, _, _ = _loss(cls=MADDPGLoss, lambda_return=1.0, gamma=0.9)
    ep = loss.checked_batch(batch, scalar_actions=False)
    c, _, next_loc = loss.compact_with_actor(ep)
    with loss.target_value_network_params.to_module(loss.value_network):
        q_next = loss.value_network(c.next_state, c.joint_next_observation(), next_loc).squeeze(-1).detach()
    want = []
    offset = 0
    for e, length in enumerate(ep.mask.sum(1).tolist()):
        r = ep.reward[e, :length]
        last_boot = 0.0 if bool(ep.terminated[e, length - 1]) else float(q_next[offset + length - 1])
        g = last_boot
        out = []
        for t in reversed(range(length)):
            g = float(r[t]) + 0.9 * g
            out.append(g)
        want += list(reversed(out))
        offset += length
    q = loss._critic(loss.value_network_params, c.state, c.joint_observation(), c.action)
    got = loss(batch)["loss_value"]
    torch.testing.assert_close(got, ((q - torch.tensor(want)) ** 2).mean())
