"""Tests of the comparison losses (MADDPG, VDN, IQL, Shapley Q, COMA) against plain references.

Every credit-assignment step is recomputed here with loops over episodes, agents,
permutations or bins, without the batched helpers of ``code_torchrl.losses``.
"""

import itertools
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import HardUpdate, SoftUpdate

from code_torchrl.losses import (
    CoDeLoss,
    ComaLoss,
    IQLLoss,
    MADDPGLoss,
    ShapleyLoss,
    VDNLoss,
    exact_coalitions,
    pad_valid,
    permutation_coalitions,
    replace_agent_actions,
    td_lambda_targets,
    td_target,
)
from code_torchrl.models import (
    AgentCritic,
    CategoricalGRUActor,
    CentralCritic,
    ComaCritic,
    GRUActor,
    ShapleyCritic,
    heading_bins,
)
from test_loss_code import LENGTHS, OBS, E, S, T, V, make_batch

N = 3
D = V * 8
U = 5
GAMMA = 0.99
ALGOS = ["maddpg", "vdn", "iql", "shapley", "shapley_exact", "coma"]

pytestmark = pytest.mark.usefixtures("seeded_quiet_losses")


def coma_batch(n=N, **kw):
    """``make_batch`` plus the categorical policy's keys (bin index, its centre, eps)."""
    td = make_batch(n=n, **kw)
    mask = td["collector", "mask"]
    index = torch.randint(0, U, (E, T, n, 1)) * mask[..., None, None]
    td["agents", "action_index"] = index
    td["agents", "action"] = heading_bins(U)[index] * mask[..., None, None]
    td["epsilon"] = torch.full((E, T, 1), 0.2) * mask[..., None]
    return td


def batch_for(algo, **kw):
    return coma_batch(**kw) if algo == "coma" else make_batch(n=N, **kw)


def make(algo, obs_key=("agents", "observation"), **kw):
    """(loss, actor, critic) with fixed initial parameters."""
    torch.manual_seed(1)
    if algo == "coma":
        actor = CategoricalGRUActor(OBS, N, U, observation_key=obs_key)
        critic = ComaCritic(N, D, S, U)
        return ComaLoss(actor, critic, n_agents=N, n_bins=U, **kw), actor, critic
    actor = GRUActor(OBS, N, observation_key=obs_key)
    if algo in ("vdn", "iql"):
        critic = AgentCritic(N, D)
        cls = VDNLoss if algo == "vdn" else IQLLoss
        return cls(actor, critic, n_agents=N, **kw), actor, critic
    if algo.startswith("shapley"):
        critic = ShapleyCritic(N, D, S)
        return ShapleyLoss(actor, critic, n_agents=N, exact=algo == "shapley_exact", **kw), actor, critic
    critic = CentralCritic(N, D, S)
    return MADDPGLoss(actor, critic, n_agents=N, **kw), actor, critic


def grads(loss, td, key="loss_actor", seed=0):
    torch.manual_seed(seed)
    loss.zero_grad(set_to_none=True)
    loss(td)[key].backward()
    return [p.grad.clone() if p.grad is not None else None for p in loss.actor_network_params.values(True, True)]


def episode(td, e, L, obs_key=("agents", "observation")):
    """One episode's valid steps as plain tensors."""
    return dict(
        obs=td[obs_key][e, :L], nobs=td["next", obs_key][e, :L],
        s=td["state"][e, :L], ns=td["next", "state"][e, :L],
        a=td["agents", "action"][e, :L, :, 0], r=td["next", "agents", "reward"][e, :L, 0, 0],
        term=td["next", "terminated"][e, :L, 0].float(),
    )


# ------------------------------------------------------------------ TD(lambda)
def test_td_lambda_targets_match_a_plain_backward_loop():
    r = torch.randn(E, T)
    v = torch.randn(E, T, 2)
    mask = torch.arange(T)[None] < torch.tensor(LENGTHS)[:, None]
    term = ((torch.arange(T)[None] == torch.tensor(LENGTHS)[:, None] - 1)
            & torch.tensor([True, False, True, True])[:, None])
    lam = 0.8
    out = td_lambda_targets(r, term, mask, v, GAMMA, lam)
    ref = torch.zeros(E, T, 2)
    for e, L in enumerate(LENGTHS):
        g = None
        for t in reversed(range(L)):
            nt = 0.0 if bool(term[e, t]) else 1.0
            cont = v[e, t] if g is None else g
            g = r[e, t] + GAMMA * nt * ((1 - lam) * v[e, t] + lam * cont)
            ref[e, t] = g
    torch.testing.assert_close(out, ref)
    # lambda = 0 is the one-step target; lambda = 1 the return (terminated rows: no bootstrap)
    torch.testing.assert_close(td_lambda_targets(r, term, mask, v, GAMMA, 0.0)[mask],
                               td_target(r[..., None], term[..., None], v, GAMMA)[mask])
    mc = td_lambda_targets(r, term, mask, v, GAMMA, 1.0)
    torch.testing.assert_close(mc[0, 0, 0], sum(GAMMA**t * r[0, t] for t in range(LENGTHS[0])))
    x = torch.randn(int(mask.sum()), 2)
    torch.testing.assert_close(pad_valid(x, mask)[mask], x)


# ------------------------------------------------------------------ VDN / IQL
def agent_q(critic, obs_i, a_i, i):
    """Q_i written out: own observation + one-hot id, own action (no batched agent axis)."""
    L = obs_i.shape[0]
    ident = torch.zeros(L, N)
    ident[:, i] = 1
    return critic.branches_forward(torch.cat([obs_i.reshape(L, -1), ident], -1), a_i[:, None])[:, 0]


@pytest.mark.parametrize("algo", ["vdn", "iql"])
def test_vdn_sum_and_iql_independence_match_reference(algo):
    loss, actor, critic = make(algo)
    td = make_batch(n=N)
    out = loss(td)
    target = loss.target_value_network_params
    lv = la = pen = 0.0
    cnt = 0
    for e, L in enumerate(LENGTHS):
        x = episode(td, e, L)
        loc = actor.forward_sequence(torch.cat([x["obs"][:1], x["nobs"]])[None])[0, ..., 0]  # [L + 1, n]
        q = [agent_q(critic, x["obs"][:, i], x["a"][:, i], i) for i in range(N)]
        with target.to_module(critic):
            qn = [agent_q(critic, x["nobs"][:, i], loc[1:, i].detach(), i) for i in range(N)]
        q_pi = [agent_q(critic, x["obs"][:, i], loc[:-1, i], i) for i in range(N)]
        if algo == "vdn":  # one TD error of the sum per step
            y = x["r"] + GAMMA * (1 - x["term"]) * sum(qn)
            lv = lv + (sum(q) - y).pow(2).sum()
            la = la - sum(q_pi).sum()
        else:  # one independent TD error per agent, each on the team reward
            for i in range(N):
                y_i = x["r"] + GAMMA * (1 - x["term"]) * qn[i]
                lv = lv + (q[i] - y_i).pow(2).sum() / N
                la = la - q_pi[i].sum() / N
        pen = pen + loc[:-1].pow(2).sum()
        cnt += L
    torch.testing.assert_close(out["loss_value"], lv / cnt, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_actor"], la / cnt + 1e-3 * pen / (cnt * N), rtol=1e-5, atol=1e-6)


def test_iql_agents_do_not_see_each_other():
    """Changing agent 1's data leaves agent 0's and 2's gradients on the critic untouched."""
    loss, *_ = make("iql", action_penalty=0.0)
    td = make_batch(n=N)
    batch = loss.episode_batch(td).compact()
    obs, act = batch.observation.clone(), batch.action.clone()

    def per_agent_value_grad(o, a):
        q = loss.agent_values(loss.value_network_params, o, a)
        return torch.autograd.grad(q[:, 0].sum() + q[:, 2].sum(), list(loss.value_network_params.values(True, True)))

    g = per_agent_value_grad(obs, act)
    obs[:, 1], act[:, 1] = torch.randn_like(obs[:, 1]), -act[:, 1]
    for a, b in zip(g, per_agent_value_grad(obs, act)):
        torch.testing.assert_close(a, b)
    vdn, *_ = make("vdn", action_penalty=0.0)
    assert not torch.allclose(vdn(td)["loss_value"], loss(td)["loss_value"])


# ------------------------------------------------------------------ MADDPG
def test_maddpg_gradient_equals_code_dpg():
    td = make_batch(n=N)
    torch.manual_seed(1)
    actor = GRUActor(OBS, N)
    critic = CentralCritic(N, D, S)
    code = CoDeLoss(actor, critic, n_agents=N, actor_update="dpg", num_samples=4)
    maddpg, *_ = make("maddpg")
    for a, b in zip(grads(code, td), grads(maddpg, td)):
        torch.testing.assert_close(a, b)
    for a, b in zip(grads(code, td, "loss_value"), grads(maddpg, td, "loss_value")):
        assert a is None and b is None  # value loss never reaches the actor
    out_c, out_m = code(td), maddpg(td)
    torch.testing.assert_close(out_c["loss_value"], out_m["loss_value"])
    assert float(out_m["baseline"]) == 0.0


# ------------------------------------------------------------------ Shapley
class GameCritic(torch.nn.Module):
    """Marginal contribution of a known game: v(C) = (sum_{j in C} w_j a_j)^2.

    Its Shapley value is phi_i = w_i a_i * sum_j w_j a_j (the square's cross terms split
    evenly between the two players).
    """

    def __init__(self, w):
        super().__init__()
        self.w = torch.nn.Parameter(torch.as_tensor(w, dtype=torch.float32))

    def forward(self, state, obs, action, mask, agent):
        x = action * mask * self.w
        with_i = x.sum(-1)
        without_i = (x * (1 - agent)).sum(-1)
        return (with_i.pow(2) - without_i.pow(2)).unsqueeze(-1)


def game_loss(n, **kw):
    actor = GRUActor(OBS, n)
    return ShapleyLoss(actor, GameCritic(torch.linspace(0.5, 2.0, n)), n_agents=n, use_state=False, **kw)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_exact_shapley_on_a_known_game_equals_the_hand_formula(n):
    loss = game_loss(n, exact=True)
    masks, weights = exact_coalitions(n)
    assert masks.shape == (2 ** (n - 1), n, n)
    torch.testing.assert_close(weights.sum(0), torch.ones(n))
    a = torch.rand(6, n) * 2 - 1
    q = loss.shapley_values(loss.value_network_params, None, torch.zeros(6, 1), a, loss.coalitions((6,), None))
    wa = torch.linspace(0.5, 2.0, n) * a
    torch.testing.assert_close(q, wa * wa.sum(-1, keepdim=True))
    # efficiency: the values add up to v(grand coalition)
    torch.testing.assert_close(q.sum(-1), wa.sum(-1).pow(2))


def test_sampled_shapley_converges_to_the_exact_value():
    n, M = 4, 3000
    loss = game_loss(n, num_permutations=M)
    exact = game_loss(n, exact=True)
    a = torch.rand(3, n) * 2 - 1
    q_s = loss.shapley_values(loss.value_network_params, None, torch.zeros(3, 1), a, loss.coalitions((3,), None))
    q_e = exact.shapley_values(exact.value_network_params, None, torch.zeros(3, 1), a, exact.coalitions((3,), None))
    torch.testing.assert_close(q_s, q_e, atol=0.05, rtol=0)
    assert not torch.allclose(q_s, q_e, atol=1e-6, rtol=0)  # sampled, not exact


def reference_shapley(critic, s, o, actions, orderings):
    """Q_i = mean over orderings of Phi_i(coalition = agents before i); ``actions[i]`` is agent i's joint action."""
    q = torch.zeros(N)
    for i in range(N):
        values = []
        for order in orderings:
            before = list(order[: list(order).index(i)])
            m = torch.zeros(N)
            m[before + [i]] = 1
            ident = torch.zeros(N)
            ident[i] = 1
            values.append(critic(s, o, actions[i] * m, m, ident).squeeze(-1))
        q[i] = torch.stack(values).mean()
    return q


class RecordingPermutations:
    def __init__(self):
        self.perms = []

    def __call__(self, batch_shape, n, num, device):
        p = torch.rand(*batch_shape, num, n, device=device).argsort(-1)
        self.perms.append(p)
        return p


def test_exact_mode_equals_the_average_over_all_n_factorial_orderings():
    loss, _, critic = make("shapley_exact")
    s, o, a = torch.randn(S), torch.randn(N * D), torch.rand(N) * 2 - 1
    q = loss.shapley_values(loss.value_network_params, s[None], o[None], a[None], loss.coalitions((1,), None))[0]
    ref = reference_shapley(critic, s, o, [a] * N, list(itertools.permutations(range(N))))
    torch.testing.assert_close(q, ref, rtol=1e-5, atol=1e-6)
    assert math.factorial(N) == 6 and exact_coalitions(N)[0].shape[0] == 4  # 4 coalitions, not 6 orderings


def test_permutation_coalitions_are_the_predecessors():
    m = permutation_coalitions(torch.tensor([[2, 0, 1]]))[0]  # ordering: agent 2, then 0, then 1
    torch.testing.assert_close(m, torch.tensor([[1.0, 0, 1], [1, 1, 1], [0, 0, 1]]))


def test_shapley_loss_matches_reference_with_recorded_permutations():
    sampler = RecordingPermutations()
    loss, actor, critic = make("shapley", permutation_sampler=sampler, num_permutations=3)
    td = make_batch(n=N)
    out = loss(td)
    assert len(sampler.perms) == 1
    perms = pad_valid(sampler.perms[0], td["collector", "mask"])  # [E, T, M, n]
    target = loss.target_value_network_params
    lv = la = 0.0
    cnt = 0
    for e, L in enumerate(LENGTHS):
        x = episode(td, e, L)
        loc = actor.forward_sequence(torch.cat([x["obs"][:1], x["nobs"]])[None])[0, ..., 0]
        for t in range(L):
            orders = [p.tolist() for p in perms[e, t]]
            o, no = x["obs"][t].reshape(-1), x["nobs"][t].reshape(-1)
            q = reference_shapley(critic, x["s"][t], o, [x["a"][t]] * N, orders).sum()
            with target.to_module(critic):
                qn = reference_shapley(critic, x["ns"][t], no, [loc[t + 1].detach()] * N, orders).sum()
            y = x["r"][t] + GAMMA * (1 - x["term"][t]) * qn
            lv = lv + (q - y).pow(2)
            # agent i: every agent acts with mu, gradient only through a_i
            acts = [torch.where(torch.arange(N) == i, loc[t], loc[t].detach()) for i in range(N)]
            la = la - reference_shapley(critic, x["s"][t], o, acts, orders).sum() / N
            cnt += 1
    torch.testing.assert_close(out["loss_value"], lv / cnt, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["loss_actor"], la / cnt, rtol=1e-5, atol=1e-6)


def test_shapley_actor_gradient_flows_through_own_action_only():
    loss, *_ = make("shapley")
    batch = loss.episode_batch(make_batch(n=N)).compact()
    loc = (torch.rand(batch.mask.numel(), N) * 2 - 1).requires_grad_()
    coal = loss.coalitions(batch.mask.shape, None)
    q = loss.shapley_values(loss.value_network_params, batch.state, batch.joint_observation(),
                            replace_agent_actions(loc.detach(), loc), coal, per_agent_actions=True)
    g0 = torch.autograd.grad(q[:, 0].sum(), loc)[0]
    assert g0[:, 0].abs().sum() > 0 and g0[:, 1:].abs().sum() == 0


# ------------------------------------------------------------------ COMA
def test_coma_baseline_is_the_policy_weighted_sum_over_bins():
    loss, actor, critic = make("coma", td_lambda=0.8)
    td = coma_batch()
    td["next", "terminated"] = td["next", "done"].clone()  # every episode ends in a terminal step
    out = loss(td)
    target = loss.target_value_network_params
    la = lv = base = 0.0
    cnt = 0
    for e, L in enumerate(LENGTHS):
        x = episode(td, e, L)
        u = td["agents", "action_index"][e, :L, :, 0]
        eps = td["epsilon"][e, :L, 0]
        logits = actor.forward_sequence(torch.cat([x["obs"][:1], x["nobs"]])[None])[0]  # [L + 1, n, U]
        pi = (1 - eps[:, None, None]) * torch.softmax(logits[:-1], -1) + eps[:, None, None] / U

        def q_bins(params, s, o, joint, i):
            others = torch.zeros(N, U)
            for j in range(N):
                if j != i:
                    others[j, joint[j]] = 1.0
            ident = torch.zeros(N)
            ident[i] = 1
            with params.to_module(critic):
                return critic(s, o, others.reshape(-1), ident)  # [U]

        for i in range(N):
            q_taken, q_next = [], []
            for t in range(L):
                o = x["obs"][t].reshape(-1)
                q = q_bins(loss.value_network_params, x["s"][t], o, u[t], i)
                b = sum(pi[t, i, k].detach() * q[k].detach() for k in range(U))
                adv = q[u[t, i]].detach() - b
                la = la - adv * torch.log(pi[t, i, u[t, i]]) / N
                base = base + b / N
                q_taken.append(q[u[t, i]])
                if t + 1 < L:  # SARSA: the next step's joint action, target critic
                    q_next.append(q_bins(target, x["ns"][t], x["nobs"][t].reshape(-1), u[t + 1], i)[u[t + 1, i]])
                else:
                    q_next.append(torch.tensor(0.0))  # terminal: not bootstrapped
            g = None
            for t in reversed(range(L)):
                cont = q_next[t] if g is None else g
                g = x["r"][t] + GAMMA * (1 - x["term"][t]) * (0.2 * q_next[t] + 0.8 * cont)
                lv = lv + (q_taken[t] - g.detach()).pow(2) / N
        cnt += L
    torch.testing.assert_close(out["loss_actor"], la / cnt, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_value"], lv / cnt, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["baseline"], base / cnt, rtol=1e-5, atol=1e-6)


def test_coma_counterfactual_baseline_formula():
    probs = torch.softmax(torch.randn(4, N, U), -1)
    q = torch.randn(4, N, U)
    ref = torch.stack([torch.stack([sum(probs[b, i, k] * q[b, i, k] for k in range(U)) for i in range(N)])
                       for b in range(4)])
    torch.testing.assert_close(ComaLoss.counterfactual_baseline(probs, q), ref)


def test_coma_hard_target_update_and_entropy():
    loss, *_ = make("coma", entropy_coef=0.01)
    updater = HardUpdate(loss, value_network_update_interval=2)  # torchrl copies on every (interval + 1)-th step
    with torch.no_grad():
        for p in loss.value_network_params.values(True, True):
            p.add_(1.0)
    before = loss.target_value_network_params.clone()
    updater.step()
    updater.step()
    for key, p in loss.target_value_network_params.items(True, True):
        torch.testing.assert_close(p, before[key])
    updater.step()
    for key, p in loss.value_network_params.items(True, True):
        torch.testing.assert_close(loss.target_value_network_params[key], p)
    out = loss(coma_batch())
    assert float(out["entropy"]) > 0 and torch.isfinite(out["loss_actor"])


# ------------------------------------------------------------------ every loss
@pytest.mark.parametrize("algo", ALGOS)
def test_padding_has_no_influence(algo):
    loss, *_ = make(algo)
    td = batch_for(algo)
    mask = td["collector", "mask"]
    noisy = td.clone()
    for key in noisy.keys(True, True):
        if key in (("collector", "mask"), "is_init") or noisy[key].dtype == torch.bool:
            continue
        x = noisy[key]
        m = mask.reshape(E, T, *([1] * (x.ndim - 2))).expand_as(x)
        if not x.is_floating_point():
            noise = torch.randint_like(x, 0, U)
        elif key == "state":
            noise = torch.full_like(x, float("nan"))
        else:
            noise = x.new_empty(x.shape).normal_(0, 50)
        noisy[key] = torch.where(m, x, noise)
    noisy["next", "terminated"] = noisy["next", "terminated"] | ~mask[..., None]
    torch.manual_seed(3)
    out_a = loss(td)
    torch.manual_seed(3)
    out_b = loss(noisy)
    for key in loss.out_keys:
        torch.testing.assert_close(out_a[key], out_b[key], msg=key)
    for a, b in zip(grads(loss, td, seed=4), grads(loss, noisy, seed=4)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("algo", ALGOS)
def test_outputs_finite_and_losses_do_not_cross(algo):
    loss, *_ = make(algo)
    out = loss(batch_for(algo))
    assert set(out.keys()) == set(loss.out_keys)
    for key in loss.out_keys:
        assert out[key].shape == () and torch.isfinite(out[key]), key
        assert out[key].requires_grad == key.startswith("loss_"), key
    actor_p = list(loss.actor_network_params.values(True, True))
    critic_p = list(loss.value_network_params.values(True, True))
    g = torch.autograd.grad(out["loss_actor"], actor_p + critic_p, retain_graph=True, allow_unused=True)
    assert all(x is None or x.abs().sum() == 0 for x in g[len(actor_p):])
    assert any(x is not None and x.abs().sum() > 0 for x in g[: len(actor_p)])
    assert all(x is None or torch.isfinite(x).all() for x in g)
    g = torch.autograd.grad(out["loss_value"], actor_p + critic_p, allow_unused=True)
    assert all(x is None or x.abs().sum() == 0 for x in g[: len(actor_p)])
    assert all(x is not None and torch.isfinite(x).all() for x in g[len(actor_p):])


@pytest.mark.parametrize("algo", ALGOS)
def test_set_keys_renamed_keys_are_honoured(algo):
    obs_key = ("agents", "obs2")
    loss, *_ = make(algo)
    renamed, *_ = make(algo, obs_key=obs_key)
    names = dict(observation=obs_key, reward=("agents", "team_r"), mask="valid")
    if loss.uses_state:
        names["state"] = "gstate"
    if algo == "coma":
        names.update(action_index=("agents", "bin"), epsilon="eps2")
    renamed.set_keys(**names)
    assert obs_key in renamed.in_keys and ("next", *obs_key) in renamed.in_keys
    td = batch_for(algo)
    td2 = td.clone()
    for old, new in [(("agents", "observation"), obs_key), (("next", "agents", "observation"), ("next", *obs_key)),
                     ("state", "gstate"), (("next", "state"), ("next", "gstate")),
                     (("next", "agents", "reward"), ("next", "agents", "team_r")), (("collector", "mask"), "valid")]:
        td2.rename_key_(old, new)
    if algo == "coma":
        td2.rename_key_(("agents", "action_index"), ("agents", "bin"))
        td2.rename_key_("epsilon", "eps2")
    torch.manual_seed(5)
    ref = loss(td)
    torch.manual_seed(5)
    out = renamed(td2)
    for key in loss.out_keys:
        torch.testing.assert_close(out[key], ref[key], msg=key)
    with pytest.raises(ValueError):
        renamed.set_keys(not_a_key="x")


@pytest.mark.parametrize("algo", ["maddpg", "vdn", "iql", "shapley"])
def test_soft_update_moves_only_the_target_critic(algo):
    loss, *_ = make(algo)
    updater = SoftUpdate(loss, tau=0.01)
    online = loss.value_network_params
    with torch.no_grad():
        for p in online.values(True, True):
            p.add_(1.0)
    before = loss.target_value_network_params.clone()
    updater.step()
    for key, p in online.items(True, True):
        torch.testing.assert_close(loss.target_value_network_params[key], before[key] + 0.01 * (p - before[key]))


@pytest.mark.parametrize(
    "algo, kwargs, match",
    [
        ("vdn", {"gamma": 2.0}, "gamma=2.0"),
        ("iql", {"value_loss": "l1"}, "value_loss='l1'"),
        ("shapley", {"num_permutations": 0}, "num_permutations=0"),
        ("coma", {"td_lambda": 1.5}, "td_lambda=1.5"),
        ("coma", {"entropy_coef": -1.0}, "entropy_coef=-1.0"),
    ],
)
def test_argument_validation(algo, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(algo, **kwargs)


def test_coma_rejects_wrong_bin_count():
    torch.manual_seed(1)
    actor = CategoricalGRUActor(OBS, N, U + 1)
    loss = ComaLoss(actor, ComaCritic(N, D, S, U), n_agents=N, n_bins=U)
    with pytest.raises(ValueError, match="n_bins"):
        loss(coma_batch())


def test_single_episode_batch_without_mask_key():
    for algo in ALGOS:
        loss, *_ = make(algo)
        td = batch_for(algo, lengths=[T] * E).exclude(("collector", "mask"))
        out = loss(TensorDict(td, batch_size=[E, T]))
        assert torch.isfinite(out["loss_value"]), algo
