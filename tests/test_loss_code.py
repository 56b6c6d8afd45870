"""Tests of CoDeLoss and the shared episode-loss helpers on synthetic padded episode batches."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from code_torchrl.losses import CoDeLoss, coalition_counterfactuals, masked_mean, td_target
from code_torchrl.models import CentralCritic, GRUActor

E, T, V, S, K = 4, 7, 5, 26, 4
OBS = (V, 4, 2)
LENGTHS = [7, 3, 5, 1]
OUT_KEYS = ["loss_actor", "loss_value", "q_tot", "baseline", "advantage_mean", "advantage_std", "td_error"]

pytestmark = pytest.mark.usefixtures("seeded_quiet_losses")


def make_batch(n=3, lengths=LENGTHS, state_key="state", obs_key=("agents", "observation"), d=1):
    """Padded episodes: obs[t + 1] == next.obs[t] inside an episode, zeros after its end.

    Actions are ``[E, T, n, d]`` (``d`` components per agent, uniform in [-1, 1])."""
    traj = torch.randn(E, T + 1, n, *OBS)
    states = torch.randn(E, T + 1, S)
    lens = torch.tensor(lengths)
    mask = torch.arange(T)[None] < lens[:, None]
    next_mask = torch.arange(T + 1)[None] <= lens[:, None]
    traj = traj * next_mask[..., None, None, None, None]
    states = states * next_mask[..., None]
    team_r = torch.randn(E, T, 1) * mask[..., None]
    last = (torch.arange(T)[None] == (lens[:, None] - 1)).unsqueeze(-1)
    terminated = last & torch.tensor([True, False, True, True])[:, None, None]  # episode 1 is truncated
    is_init = torch.zeros(E, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    return TensorDict(
        {
            obs_key: traj[:, :-1],
            ("agents", "action"): (torch.rand(E, T, n, d) * 2 - 1) * mask[..., None, None],
            state_key: states[:, :-1],
            "is_init": is_init,
            ("collector", "mask"): mask,
            "next": {
                obs_key: traj[:, 1:],
                state_key: states[:, 1:],
                ("agents", "reward"): team_r.unsqueeze(-2).expand(E, T, n, 1).clone(),
                "terminated": terminated,
                "done": last.clone(),
            },
        },
        batch_size=[E, T],
    )


def make_loss(n=3, state_dim=S, obs_key=("agents", "observation"), d=1, **kw):
    torch.manual_seed(1)
    actor = GRUActor(OBS, n, observation_key=obs_key, action_dim=d)
    critic = CentralCritic(n, V * 8, state_dim, action_dim=d)
    kw.setdefault("num_samples", K)
    kw.setdefault("actor_update", "stochastic")  # the reference losses below are written for it
    return CoDeLoss(actor, critic, n_agents=n, **kw), actor, critic


class RecordingSampler:
    def __init__(self):
        self.samples = []

    def __call__(self, shape, device, dtype):
        s = torch.rand(shape, device=device, dtype=dtype) * 2 - 1
        self.samples.append(s)
        return s


def reference_baseline(critic, state, joint_obs, action, samples, vector=False):
    """Algorithm 2 written plainly: for i, for j != i, for l.

    Scalar actions ``[*, n]`` with samples ``[*, n, J, K]``, or with ``vector=True``
    actions ``[*, n, d]`` with samples ``[*, n, J, K, d]``."""
    act, smp = (action, samples) if vector else (action.unsqueeze(-1), samples.unsqueeze(-1))
    n = act.shape[-2]
    b = act.new_zeros(act.shape[:-1])
    with torch.no_grad():
        for i in range(n):
            others = [j for j in range(n) if j != i] or [None]
            values = []
            for c, j in enumerate(others):
                for k in range(smp.shape[-2]):
                    a, m = act.clone(), act.new_ones(act.shape[:-1])
                    if j is not None:
                        a[..., j, :], m[..., j] = 0.0, 0.0
                    a[..., i, :] = smp[..., i, c, k, :]
                    values.append(critic(state, joint_obs, a if vector else a[..., 0], m).squeeze(-1))
            b[..., i] = torch.stack(values).mean(0)
    return b


def reference_losses(loss, actor, critic, td, n, samples, use_state=True, vector=False):
    """Stochastic-update losses of one batch recomputed episode by episode (loops, no shared
    helpers); ``samples [E, T, n, J, K(, d)]`` are the counterfactual actions the loss drew.
    For vector actions the log-density sums over the ``d`` components."""
    la, lv, cnt = 0.0, 0.0, 0
    target = loss.target_value_network_params

    def as_critic_input(x):  # the critic of scalar actions takes [*, n]
        return x if vector else x[..., 0]

    for e, L in enumerate(LENGTHS):
        obs = td["agents", "observation"][e, :L]
        nobs = td["next", "agents", "observation"][e, :L]
        loc = actor.forward_sequence(torch.cat([obs[:1], nobs]).unsqueeze(0))[0]  # [L + 1, n, d]
        s, ns = (td["state"][e, :L], td["next", "state"][e, :L]) if use_state else (None, None)
        a = td["agents", "action"][e, :L]  # [L, n, d]
        r = td["next", "agents", "reward"][e, :L, 0, 0]
        term = td["next", "terminated"][e, :L, 0].float()
        with target.to_module(critic):
            qn = critic(ns, nobs.reshape(L, -1), as_critic_input(loc[1:].detach())).squeeze(-1)
        y = (r + 0.99 * (1 - term) * qn).detach()
        q = critic(s, obs.reshape(L, -1), as_critic_input(a)).squeeze(-1)
        lv = lv + (q - y).pow(2).sum()
        b = reference_baseline(critic, s, obs.reshape(L, -1), as_critic_input(a), samples[e, :L], vector=vector)
        adv = q.detach()[:, None] - b
        logp = torch.distributions.Normal(loc[:-1], 0.2).log_prob(a).sum(-1)  # [L, n]
        la = la - (logp * adv).sum() / n
        cnt += L
    return la / cnt, lv / cnt


def test_batched_baseline_matches_reference_loop():
    loss, actor, critic = make_loss()
    td = make_batch()
    batch = loss.episode_batch(td)
    samples = torch.rand(E, T, 3, 2, K) * 2 - 1
    obs_j = batch.joint_observation()
    b = loss.compute_baseline(batch.state, obs_j, batch.action, samples)
    torch.testing.assert_close(b, reference_baseline(critic, batch.state, obs_j, batch.action, samples))
    assert b.shape == (E, T, 3)


def test_the_baseline_computed_a_few_steps_at_a_time_equals_one_call(monkeypatch):
    import code_torchrl.losses.code as code_module

    loss, actor, critic = make_loss()
    batch = loss.episode_batch(make_batch()).compact()  # [N] valid steps, as the losses pass them
    samples = torch.rand(batch.mask.shape[0], 3, 2, K) * 2 - 1
    obs_j = batch.joint_observation()
    whole = loss.compute_baseline(batch.state, obs_j, batch.action, samples)
    monkeypatch.setattr(code_module, "BASELINE_QUERIES_PER_CALL", 2 * 3 * 2 * K)  # two steps a call
    chunked = loss.compute_baseline(batch.state, obs_j, batch.action, samples)
    torch.testing.assert_close(chunked, whole)
    torch.testing.assert_close(chunked, reference_baseline(critic, batch.state, obs_j, batch.action, samples))


def test_counterfactual_tensor_layout():
    a = torch.tensor([0.1, 0.2, 0.3])
    u = torch.arange(3 * 2 * 2, dtype=torch.float).reshape(3, 2, 2) + 10
    cf, m = coalition_counterfactuals(a, u)
    assert cf.shape == m.shape == (3, 2, 2, 3)
    # agent 1, coalition without agent 2 (its 2nd other agent), sample 1
    torch.testing.assert_close(cf[1, 1, 1], torch.tensor([0.1, u[1, 1, 1], 0.0]))
    torch.testing.assert_close(m[1, 1, 1], torch.tensor([1.0, 1.0, 0.0]))
    # agent 2, coalition without agent 0
    torch.testing.assert_close(cf[2, 0, 0], torch.tensor([0.0, 0.2, u[2, 0, 0]]))


def test_forward_matches_reference_with_recorded_samples():
    sampler = RecordingSampler()
    loss, actor, critic = make_loss(action_sampler=sampler)
    td = make_batch()
    out = loss(td)
    mask = td["collector", "mask"]
    # the loss draws samples only for the valid steps (critics run on compacted [N] rows)
    assert len(sampler.samples) == 1 and sampler.samples[0].shape == (int(mask.sum()), 3, 2, K)
    full = torch.zeros(E, T, 3, 2, K)
    full[mask] = sampler.samples[0]
    ref_actor, ref_value = reference_losses(loss, actor, critic, td, 3, full)
    torch.testing.assert_close(out["loss_value"], ref_value, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_actor"], ref_actor, rtol=1e-5, atol=1e-6)
    assert set(out.keys()) == set(OUT_KEYS)
    for key in ("q_tot", "baseline", "advantage_mean", "advantage_std", "td_error"):
        assert out[key].shape == () and not out[key].requires_grad


def actor_grads(loss, td, seed=0):
    torch.manual_seed(seed)
    loss.zero_grad(set_to_none=True)
    loss(td)["loss_actor"].backward()
    return [p.grad.clone() for p in loss.actor_network_params.values(True, True)]


@pytest.mark.parametrize("update, same", [("dpg", True), ("stochastic", False)])
def test_baseline_only_matters_for_the_stochastic_update(update, same):
    td = make_batch()
    cf, *_ = make_loss(baseline="counterfactual", actor_update=update)
    nd, *_ = make_loss(baseline="default_action", actor_update=update)
    g_cf, g_nd = actor_grads(cf, td), actor_grads(nd, td)
    equal = all(torch.allclose(a, b, atol=1e-7, rtol=1e-5) for a, b in zip(g_cf, g_nd))
    assert equal is same
    assert any(g.abs().sum() > 0 for g in g_cf)


@pytest.mark.parametrize("update", ["dpg", "stochastic"])
def test_losses_do_not_cross_into_the_other_network(update):
    loss, actor, critic = make_loss(actor_update=update, action_penalty=0.1)
    out = loss(make_batch())
    actor_p = list(loss.actor_network_params.values(True, True))
    critic_p = list(loss.value_network_params.values(True, True))
    g = torch.autograd.grad(out["loss_actor"], actor_p + critic_p, retain_graph=True, allow_unused=True)
    assert all(x is None or x.abs().sum() == 0 for x in g[len(actor_p):])
    assert any(x is not None and x.abs().sum() > 0 for x in g[: len(actor_p)])
    g = torch.autograd.grad(out["loss_value"], actor_p + critic_p, allow_unused=True)
    assert all(x is None or x.abs().sum() == 0 for x in g[: len(actor_p)])
    assert all(x is not None for x in g[len(actor_p):])


@pytest.mark.parametrize("update", ["dpg", "stochastic"])
def test_padding_has_no_influence(update):
    loss, *_ = make_loss(actor_update=update, normalize_advantage=update == "stochastic")
    td = make_batch()
    mask = td["collector", "mask"]
    noisy = td.clone()
    for key in noisy.keys(True, True):
        if key in (("collector", "mask"), "is_init") or not noisy[key].is_floating_point():
            continue
        x = noisy[key]
        m = mask.reshape(E, T, *([1] * (x.ndim - 2))).expand_as(x)
        noisy[key] = torch.where(m, x, torch.full_like(x, float("nan")) if key == "state"
                                 else x.new_empty(x.shape).normal_(0, 50))
    # the terminal step of a padded row may also be flagged done/terminated after its end
    noisy["next", "terminated"] = noisy["next", "terminated"] | ~mask[..., None]
    torch.manual_seed(3)
    out_a = loss(td)
    torch.manual_seed(3)
    out_b = loss(noisy)
    for key in OUT_KEYS:
        torch.testing.assert_close(out_a[key], out_b[key], msg=key)
    g_a, g_b = actor_grads(loss, td, 4), actor_grads(loss, noisy, 4)
    for a, b in zip(g_a, g_b):
        torch.testing.assert_close(a, b)


def test_set_keys_renamed_keys_are_honoured():
    obs_key = ("agents", "obs2")
    loss, *_ = make_loss(actor_update="stochastic")
    renamed, *_ = make_loss(actor_update="stochastic", obs_key=obs_key)
    renamed.set_keys(observation=obs_key, state="gstate", reward=("agents", "team_r"), mask="valid")
    assert obs_key in renamed.in_keys and ("next", "gstate") in renamed.in_keys
    td = make_batch()
    td2 = make_batch(state_key="gstate", obs_key=obs_key)
    td2.update(td.exclude(("agents", "observation"), ("next", "agents", "observation"), "state", ("next", "state")))
    td2[obs_key] = td["agents", "observation"]
    td2["next", obs_key] = td["next", "agents", "observation"]
    td2["gstate"], td2["next", "gstate"] = td["state"], td["next", "state"]
    td2.rename_key_(("next", "agents", "reward"), ("next", "agents", "team_r"))
    td2.rename_key_(("collector", "mask"), "valid")
    td2 = td2.exclude(("agents", "observation"), ("next", "agents", "observation"), "state", ("next", "state"))
    torch.manual_seed(5)
    ref = loss(td)
    torch.manual_seed(5)
    out = renamed(td2)
    for key in OUT_KEYS:
        torch.testing.assert_close(out[key], ref[key], msg=key)
    with pytest.raises(ValueError):
        renamed.set_keys(not_a_key="x")


def test_soft_update_moves_only_the_target_critic():
    loss, *_ = make_loss()
    updater = SoftUpdate(loss, tau=0.01)
    assert not hasattr(loss, "target_actor_network_params") or all(
        t.data_ptr() == p.data_ptr()
        for t, p in zip(loss.target_actor_network_params.values(True, True),
                        loss.actor_network_params.values(True, True))
    )
    online = loss.value_network_params
    with torch.no_grad():
        for p in online.values(True, True):
            p.add_(1.0)
    before = loss.target_value_network_params.clone()
    updater.step()
    after = loss.target_value_network_params
    for key, p in online.items(True, True):
        expected = before[key] + 0.01 * (p - before[key])
        torch.testing.assert_close(after[key], expected)
        assert (after[key] - before[key]).abs().sum() > 0


def test_single_agent():
    sampler = RecordingSampler()
    loss, actor, critic = make_loss(n=1, action_sampler=sampler, actor_update="stochastic")
    td = make_batch(n=1)
    out = loss(td)
    (out["loss_actor"] + out["loss_value"]).backward()
    samples = sampler.samples[0]
    batch = loss.episode_batch(td).compact()
    assert samples.shape == (batch.mask.numel(), 1, 1, K)
    b = loss.compute_baseline(batch.state, batch.joint_observation(), batch.action, samples)
    torch.testing.assert_close(b, reference_baseline(critic, batch.state, batch.joint_observation(), batch.action,
                                                     samples))
    torch.testing.assert_close(out["baseline"], masked_mean(b, batch.mask))


def test_without_state():
    loss, *_ = make_loss(state_dim=None, use_state=False, actor_update="dpg")
    td = make_batch().exclude("state", ("next", "state"))
    out = loss(td)
    assert torch.isfinite(out["loss_actor"]) and torch.isfinite(out["loss_value"])
    assert "state" not in loss.in_keys


def test_td_target_and_masked_mean():
    r = torch.tensor([[1.0, 2.0]])
    term = torch.tensor([[False, True]])
    nv = torch.tensor([[10.0, 10.0]])
    torch.testing.assert_close(td_target(r, term, nv, 0.5), torch.tensor([[6.0, 2.0]]))
    x = torch.tensor([[1.0, float("nan")], [3.0, 5.0]])
    m = torch.tensor([[True, False], [True, True]])
    torch.testing.assert_close(masked_mean(x, m), torch.tensor(3.0))


def test_rejects_rows_with_several_episodes():
    loss, *_ = make_loss()
    td = make_batch()
    td["is_init"][0, 3] = True
    with pytest.raises(ValueError, match="one episode per row"):
        loss(td)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"baseline": "coma"}, "baseline='coma'"),
        ({"actor_update": "ppo"}, "actor_update='ppo'"),
        ({"num_samples": 0}, "num_samples=0"),
        ({"value_loss": "l1"}, "value_loss='l1'"),
        ({"sigma": 0.0}, "sigma=0.0"),
        ({"actor_update": "dpg", "normalize_advantage": True}, "normalize_advantage"),
    ],
)
def test_argument_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_loss(**kwargs)


def test_make_value_estimator():
    loss, *_ = make_loss()
    loss.make_value_estimator(gamma=0.5)
    assert loss.gamma == 0.5
    from torchrl.objectives.utils import ValueEstimators

    with pytest.raises(NotImplementedError):
        loss.make_value_estimator(ValueEstimators.GAE)
