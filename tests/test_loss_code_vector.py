"""CoDeLoss and its helpers with ``d``-component actions per agent (``[E, T, n, d]``, e.g. VMAS's 2-D forces).

References are plain loops over episodes, agents, coalitions and samples, as in
``test_loss_code.py``; a masked agent has all ``d`` components 0 and its one mask bit 0.
"""


import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from code_torchrl.losses import (
    CoDeLoss,
    IQLLoss,
    MADDPGLoss,
    ShapleyLoss,
    VDNLoss,
    coalition_counterfactuals,
    default_action_variants,
    masked_mean,
    replace_agent_actions,
    uniform_action_sampler,
)
from code_torchrl.models import AgentCritic, CentralCritic, GRUActor, ShapleyCritic
from test_loss_code import (
    LENGTHS,
    OBS,
    OUT_KEYS,
    E,
    RecordingSampler,
    S,
    T,
    V,
    make_batch,
    make_loss,
    reference_baseline,
    reference_losses,
)

D2 = 2
K = 4

pytestmark = pytest.mark.usefixtures("seeded_quiet_losses")


def recorded_forward(n, **kw):
    sampler = RecordingSampler()
    loss, actor, critic = make_loss(n=n, d=D2, action_sampler=sampler, num_samples=K, actor_update="stochastic", **kw)
    td = make_batch(n=n, d=D2)
    if not kw.get("use_state", True):
        td = td.exclude("state", ("next", "state"))
    out = loss(td)
    mask = td["collector", "mask"]
    J = max(n - 1, 1)
    assert len(sampler.samples) == 1 and sampler.samples[0].shape == (int(mask.sum()), n, J, K, D2)
    full = torch.zeros(E, T, n, J, K, D2)
    full[mask] = sampler.samples[0]
    return loss, actor, critic, td, out, full


# ------------------------------------------------------------------- helpers
def test_counterfactual_tensor_layout_vector():
    a = torch.tensor([[0.1, -0.1], [0.2, -0.2], [0.3, -0.3]])  # [n = 3, d = 2]
    u = torch.arange(3 * 2 * 2 * 2, dtype=torch.float).reshape(3, 2, 2, 2) + 10  # [n, J, K, d]
    cf, m = coalition_counterfactuals(a, u, vector=True)
    assert cf.shape == (3, 2, 2, 3, 2) and m.shape == (3, 2, 2, 3)
    # agent 1, coalition without agent 2 (its 2nd other agent), sample 1
    torch.testing.assert_close(cf[1, 1, 1], torch.stack([a[0], u[1, 1, 1], torch.zeros(2)]))
    torch.testing.assert_close(m[1, 1, 1], torch.tensor([1.0, 1.0, 0.0]))
    # agent 2, coalition without agent 0
    torch.testing.assert_close(cf[2, 0, 0], torch.stack([torch.zeros(2), a[1], u[2, 0, 0]]))
    with pytest.raises(ValueError, match="do not end with"):
        coalition_counterfactuals(a, u[..., :1], vector=True)


def test_vector_helpers_with_one_component_equal_the_scalar_ones():
    a, new = torch.randn(5, 3), torch.randn(5, 3)
    u = torch.randn(5, 3, 2, K)
    cf, m = coalition_counterfactuals(a, u)
    cf_v, m_v = coalition_counterfactuals(a.unsqueeze(-1), u.unsqueeze(-1), vector=True)
    torch.testing.assert_close(cf_v.squeeze(-1), cf)
    torch.testing.assert_close(m_v, m)
    torch.testing.assert_close(replace_agent_actions(a.unsqueeze(-1), new.unsqueeze(-1), vector=True).squeeze(-1),
                               replace_agent_actions(a, new))
    var, vm = default_action_variants(torch.randn(5, 3, D2), vector=True)
    assert var.shape == (5, 3, 3, D2) and vm.shape == (5, 3, 3)
    assert (var.diagonal(dim1=1, dim2=2) == 0).all()


def test_uniform_sampler_per_component_box():
    sample = uniform_action_sampler([-1.0, 0.0], [1.0, 0.5])
    x = sample(torch.Size([2000, D2]), torch.device("cpu"), torch.float32)
    assert (x[:, 0] >= -1).all() and (x[:, 0] <= 1).all() and x[:, 0].min() < -0.9
    assert (x[:, 1] >= 0).all() and (x[:, 1] <= 0.5).all() and x[:, 1].max() > 0.45


# ------------------------------------------------------------------- models
def test_critic_action_branch_layout():
    n, obs_dim = 3, 8
    scalar = CentralCritic(n, obs_dim, 5)
    assert scalar.branches[-1].weight.shape == (32, 2 * n)  # unchanged for d = 1: checkpoints still load
    critic = CentralCritic(n, obs_dim, None, action_dim=D2)
    obs_branch, action_branch = critic.branches
    assert action_branch.weight.shape == (32, (D2 + 1) * n)
    obs, act = torch.randn(6, n * obs_dim), torch.randn(6, n, D2)
    mask = torch.tensor([1.0, 0.0, 1.0]).expand(6, n)
    a_in = torch.cat([act.reshape(6, -1), mask], -1)  # agent 0's components, agent 1's, ..., then the mask bits
    emb = torch.cat([F.relu(obs_branch(obs)), F.relu(action_branch(a_in))], -1)
    ref = critic.out(F.relu(critic.joint(emb)))
    torch.testing.assert_close(critic(None, obs, act, mask), ref)
    torch.testing.assert_close(critic(None, obs, act), critic(None, obs, act, torch.ones(6, n)))
    with pytest.raises(ValueError, match=r"does not end with \[n=3, d=2\]"):
        critic(None, obs, act.reshape(6, -1))


def test_actor_writes_d_components():
    actor = GRUActor(OBS, 3, action_dim=D2)
    td = TensorDict({("agents", "observation"): torch.randn(5, 3, *OBS),
                     "is_init": torch.ones(5, 1, dtype=torch.bool)}, [5])
    loc = actor(td)["agents", "loc"]
    assert loc.shape == (5, 3, D2) and loc.abs().max() <= 1
    assert actor.forward_sequence(torch.randn(2, T, 3, *OBS)).shape == (2, T, 3, D2)


# ------------------------------------------------------------------- loss
@pytest.mark.parametrize("baseline", ["counterfactual", "default_action"])
def test_batched_baseline_matches_reference_loop_vector(baseline):
    loss, actor, critic = make_loss(d=D2, baseline=baseline, num_samples=K)
    batch = loss.episode_batch(make_batch(d=D2))
    assert batch.vector_actions and batch.action_dim == D2 and batch.n_agents == 3
    assert batch.action.shape == (E, T, 3, D2)
    obs_j = batch.joint_observation()
    if baseline == "counterfactual":
        samples = torch.rand(E, T, 3, 2, K, D2) * 2 - 1
        b = loss.compute_baseline(batch.state, obs_j, batch.action, samples)
        ref = reference_baseline(critic, batch.state, obs_j, batch.action, samples, vector=True)
    else:
        b = loss.compute_baseline(batch.state, obs_j, batch.action)
        ref = torch.stack([
            critic(batch.state, obs_j, torch.where(torch.arange(3)[:, None] == i, 0.0, batch.action)).squeeze(-1)
            for i in range(3)
        ], -1).detach()
    assert b.shape == (E, T, 3)
    torch.testing.assert_close(b, ref)


def test_forward_matches_reference_vector():
    loss, actor, critic, td, out, samples = recorded_forward(3)
    ref_actor, ref_value = reference_losses(loss, actor, critic, td, 3, samples, vector=True)
    torch.testing.assert_close(out["loss_value"], ref_value, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_actor"], ref_actor, rtol=1e-5, atol=1e-6)
    assert set(out.keys()) == set(OUT_KEYS)


def test_single_agent_vector():
    loss, actor, critic, td, out, samples = recorded_forward(1, use_state=False, state_dim=None)
    (out["loss_actor"] + out["loss_value"]).backward()
    ref_actor, ref_value = reference_losses(loss, actor, critic, td, 1, samples, use_state=False, vector=True)
    torch.testing.assert_close(out["loss_value"], ref_value, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_actor"], ref_actor, rtol=1e-5, atol=1e-6)
    batch = loss.episode_batch(td).compact()
    b = loss.compute_baseline(None, batch.joint_observation(), batch.action, samples[td["collector", "mask"]])
    torch.testing.assert_close(out["baseline"], masked_mean(b, batch.mask))


@pytest.mark.parametrize("cls", [CoDeLoss, MADDPGLoss])
def test_dpg_update_vector(cls):
    """The deterministic update: -mean_{t,i} Q(a with a_i <- pi(tau_i)); gradients reach the actor only."""
    torch.manual_seed(1)
    actor, critic = GRUActor(OBS, 3, action_dim=D2), CentralCritic(3, V * 8, S, action_dim=D2)
    kw = {"actor_update": "dpg"} if cls is CoDeLoss else {}
    loss = cls(actor, critic, n_agents=3, **kw)
    td = make_batch(d=D2)
    out = loss(td)
    ref, cnt = 0.0, 0
    for e, L in enumerate(LENGTHS):
        obs = td["agents", "observation"][e, :L]
        loc = actor.forward_sequence(torch.cat([obs[:1], td["next", "agents", "observation"][e, :L]]).unsqueeze(0))[0]
        a, s = td["agents", "action"][e, :L], td["state"][e, :L]
        for i in range(3):
            ai = torch.cat([a[:, :i], loc[:-1, i : i + 1], a[:, i + 1 :]], 1)
            ref = ref - critic(s, obs.reshape(L, -1), ai).sum()
        cnt += 3 * L
    if cls is CoDeLoss:
        ref = ref + out["baseline"] * cnt  # loss_actor = -mean(Q_i - b_i)
    torch.testing.assert_close(out["loss_actor"], ref / cnt, rtol=1e-5, atol=1e-5)
    actor_p = list(loss.actor_network_params.values(True, True))
    g = torch.autograd.grad(out["loss_actor"], actor_p)
    assert any(x.abs().sum() > 0 for x in g)


def test_set_keys_renamed_keys_are_honoured_vector():
    """Another environment's key names, no global state: the same losses as with the default keys."""
    def build(**keys):
        torch.manual_seed(1)
        actor = GRUActor(OBS, 3, action_dim=D2, observation_key=keys.get("observation", ("agents", "observation")),
                         is_init_key=keys.get("is_init", "is_init"), out_key=keys.get("loc", ("agents", "loc")))
        loss = CoDeLoss(actor, CentralCritic(3, V * 8, None, action_dim=D2), n_agents=3, use_state=False,
                        actor_update="stochastic", num_samples=K)
        if keys:
            loss.set_keys(**keys)
        return loss

    names = {
        "observation": ("robots", "obs"), "action": ("robots", "force"), "loc": ("robots", "mean"),
        "reward": ("robots", "rew"), "terminated": "term", "done": "finished", "mask": "valid", "is_init": "first",
    }
    loss, renamed = build(), build(**names)
    assert ("next", "robots", "rew") in renamed.in_keys and ("robots", "force") in renamed.in_keys
    assert "state" not in renamed.in_keys and ("agents", "action") not in renamed.in_keys
    td = make_batch(d=D2).exclude("state", ("next", "state"))
    td2 = TensorDict({
        ("robots", "obs"): td["agents", "observation"], ("robots", "force"): td["agents", "action"],
        "valid": td["collector", "mask"], "first": td["is_init"],
        ("next", "robots", "obs"): td["next", "agents", "observation"],
        ("next", "robots", "rew"): td["next", "agents", "reward"],
        ("next", "term"): td["next", "terminated"], ("next", "finished"): td["next", "done"],
    }, batch_size=[E, T])
    torch.manual_seed(5)
    ref = loss(td)
    torch.manual_seed(5)
    out = renamed(td2)
    for key in OUT_KEYS:
        torch.testing.assert_close(out[key], ref[key], msg=key)


def test_actor_with_wrong_action_dim_is_reported():
    torch.manual_seed(1)
    loss = CoDeLoss(GRUActor(OBS, 3), CentralCritic(3, V * 8, S, action_dim=D2), n_agents=3)
    with pytest.raises(ValueError, match="writes 1 values per agent"):
        loss(make_batch(d=D2))


@pytest.mark.parametrize("algo", ["vdn", "iql", "shapley"])
def test_scalar_only_losses_reject_vector_actions(algo):
    actor = GRUActor(OBS, 3)
    if algo == "shapley":
        loss = ShapleyLoss(actor, ShapleyCritic(3, V * 8, S), n_agents=3)
    else:
        loss = (VDNLoss if algo == "vdn" else IQLLoss)(actor, AgentCritic(3, V * 8), n_agents=3)
    with pytest.raises(ValueError, match="supports one scalar action per agent; got 2 components"):
        loss(make_batch(d=D2))
