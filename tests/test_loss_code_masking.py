"""Masked joint actions in CoDe's critic: coalition dropout in its training (``mask_dropout``),
the masked-shift diagnostic, and the on-policy form of Lemma 1 (``actor_update="on_policy"``)."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from code_torchrl.algorithms import ExplorationConfig, TaskSpec, algo_config
from code_torchrl.errors import ConfigError
from code_torchrl.losses import CoDeLoss, MADDPGLoss, masked_shift, td_target
from code_torchrl.models import CentralCritic, GRUActor
from test_loss_code import LENGTHS, OBS, S, V, make_batch, make_loss

pytestmark = pytest.mark.usefixtures("seeded_quiet_losses")


class RecordingCritic(nn.Module):
    """A critic that remembers what each call was given (and whether it could train on it)."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner
        self.calls = []

    def forward(self, state, obs, action, mask=None):
        self.calls.append({"grad": torch.is_grad_enabled(), "action": action.detach().clone(),
                           "mask": None if mask is None else mask.detach().clone()})
        return self.inner(state, obs, action, mask)


def recording_loss(cls=MADDPGLoss, d=1, **kw):
    torch.manual_seed(1)
    actor = GRUActor(OBS, 3, action_dim=d)
    critic = RecordingCritic(CentralCritic(3, V * 8, S, action_dim=d))
    if cls is CoDeLoss:
        kw.setdefault("actor_update", "dpg")
    return cls(actor, critic, n_agents=3, **kw), actor, critic


def grads(loss, out):
    loss.zero_grad(set_to_none=True)
    (out["loss_actor"] + out["loss_value"]).backward()
    return [None if p.grad is None else p.grad.clone() for p in loss.parameters()]


# ---------------------------------------------------------------- mask_dropout
@pytest.mark.parametrize("kw", [dict(actor_update="dpg"), dict(actor_update="stochastic", normalize_advantage=True),
                                dict(actor_update="on_policy", baseline="default_action")])
def test_mask_dropout_off_is_the_loss_without_it(kw):
    td = make_batch()
    runs = {}
    for name, extra in (("without", {}), ("off", {"mask_dropout": 0.0}), ("on", {"mask_dropout": 0.3})):
        loss, *_ = make_loss(**kw, **extra)
        torch.manual_seed(5)
        out = loss(td)
        runs[name] = (out, grads(loss, out), torch.get_rng_state())
    (ref, g_ref, rng_ref), (off, g_off, rng_off), (on, _, rng_on) = runs["without"], runs["off"], runs["on"]
    for key in ref.keys():
        assert torch.equal(off[key], ref[key]), key
    assert all((a is None and b is None) or torch.equal(a, b) for a, b in zip(g_off, g_ref))
    assert torch.equal(rng_off, rng_ref)  # not one random number more
    assert not torch.equal(on["loss_value"], ref["loss_value"]) and not torch.equal(rng_on, rng_ref)


def test_no_random_numbers_are_drawn_when_off():
    td = make_batch()
    for p, same in ((0.0, True), (0.2, False)):
        loss, *_ = recording_loss(mask_dropout=p)  # MADDPG without target noise draws nothing else
        before = torch.get_rng_state()
        loss(td)
        assert torch.equal(torch.get_rng_state(), before) is same


@pytest.mark.parametrize("d", [1, 2])
def test_the_critic_trains_on_masked_joint_actions(d):
    p = 0.4
    loss, _, critic = recording_loss(d=d, mask_dropout=p)
    td = make_batch(d=d)
    action = loss.episode_batch(td).compact().action
    bits = []
    for _ in range(10):
        critic.calls.clear()
        loss(td)
        rows = [c for c in critic.calls if c["action"].shape == action.shape]  # the others: the actor's variants
        trained = [c for c in rows if c["grad"]]
        assert len(trained) == 1  # the regression; Q for the actor and the diagnostics has no gradient
        mask = trained[0]["mask"]
        assert mask.shape == action.shape[:2] and set(mask.unique().tolist()) <= {0.0, 1.0}
        keep = mask.unsqueeze(-1) if d > 1 else mask
        torch.testing.assert_close(trained[0]["action"], action * keep, rtol=0, atol=0)  # masked: action 0 too
        # the TD target's next joint action and q_tot (Q of the whole replayed joint action): every bit on
        assert [c["mask"] for c in rows if not c["grad"]] == [None, None]
        bits.append(mask)
    dropped = 1.0 - torch.cat(bits).mean()
    assert abs(float(dropped) - p) < 0.08
    plain, _, plain_critic = recording_loss(d=d)
    plain(td)
    assert all(c["mask"] is None for c in plain_critic.calls)


def test_dropout_changes_the_regression_only():
    td = make_batch()
    outs = []
    for p in (0.0, 0.5):
        loss, *_ = recording_loss(mask_dropout=p)
        outs.append(loss(td))
    off, on = outs
    for key in ("q_tot", "td_error", "loss_actor"):
        assert torch.equal(on[key], off[key]), key
    assert not torch.equal(on["loss_value"], off["loss_value"])


def test_masked_rows_regress_onto_the_unmasked_td_target():
    """A masked row fits the same y = r + gamma Qbar(s', o', pi(o')) (every bit on) as without dropout."""
    loss, actor, critic = recording_loss(mask_dropout=0.5)
    td = make_batch()
    out = loss(td)
    mask = next(c["mask"] for c in critic.calls if c["grad"] and c["mask"] is not None)  # [N, n], valid steps in order
    lv, row = 0.0, 0
    with torch.no_grad():
        for e, L in enumerate(LENGTHS):
            obs, nobs = td["agents", "observation"][e, :L], td["next", "agents", "observation"][e, :L]
            loc = actor.forward_sequence(torch.cat([obs[:1], nobs]).unsqueeze(0))[0, :, :, 0]  # [L + 1, n]
            with loss.target_value_network_params.to_module(critic):
                qn = critic(td["next", "state"][e, :L], nobs.reshape(L, -1), loc[1:]).squeeze(-1)
            r, term = td["next", "agents", "reward"][e, :L, 0, 0], td["next", "terminated"][e, :L, 0]
            y = td_target(r, term, qn, 0.99)
            m = mask[row: row + L]
            a = td["agents", "action"][e, :L, :, 0] * m
            q = critic(td["state"][e, :L], obs.reshape(L, -1), a, m).squeeze(-1)
            lv, row = lv + (q - y).pow(2).sum(), row + L
    torch.testing.assert_close(out["loss_value"], lv / row, rtol=1e-5, atol=1e-6)


def test_mask_dropout_is_checked_by_the_loss():
    with pytest.raises(ValueError, match=r"mask_dropout=1.0 is invalid; allowed: a float in \[0, 1\)"):
        make_loss(mask_dropout=1.0)
    with pytest.raises(ValueError, match="mask_dropout=-0.1 is invalid"):
        recording_loss(mask_dropout=-0.1)


TASK = TaskSpec(n_agents=2, obs_shape=(3, 4, 2), state_dim=16, n_obstacles=1)


@pytest.mark.parametrize("name", ["code", "naive_default", "maddpg"])
def test_the_mask_aware_critics_take_mask_dropout(name):
    algo = algo_config({"name": name, "mask_dropout": 0.25})
    algo.check()
    assert algo.build(TASK, ExplorationConfig()).loss.mask_dropout == 0.25
    for bad in (1.0, -0.5):
        with pytest.raises(ConfigError, match=rf"^algo.mask_dropout={bad} is invalid; allowed: a float in \[0, 1\)$"):
            algo_config({"name": name, "mask_dropout": bad}).check()


@pytest.mark.parametrize("name", ["vdn", "iql", "shapley", "coma"])
def test_the_other_algorithms_refuse_mask_dropout(name):
    with pytest.raises(ConfigError, match=rf"^algo.mask_dropout is not an option of algo={name}; its options: "):
        algo_config({"name": name, "mask_dropout": 0.1})


# ------------------------------------------------------------------- on_policy
class ConstantActor(TensorDictModuleBase):
    """``pi(tau_i) = mu_i`` whatever it observes: the gradient of the actor loss is the one in ``mu``."""

    def __init__(self, mu):
        super().__init__()
        self.mu = nn.Parameter(torch.tensor(mu))
        self.in_keys = [("agents", "observation"), "is_init"]
        self.out_keys = [("agents", "loc")]

    def forward(self, td):
        return td.set(("agents", "loc"), self.mu.view(-1, 1).expand(*td.batch_size, -1, 1))


class LinearCritic(nn.Module):
    """``Q = sum_j m_j (c_j a_j + w_j)``: linear in each action, every mask bit worth ``w_j``."""

    def __init__(self, c, w):
        super().__init__()
        self.c, self.w = nn.Parameter(torch.tensor(c)), nn.Parameter(torch.tensor(w))

    def forward(self, state, obs, action, mask=None):
        mask = torch.ones_like(action) if mask is None else mask
        return (mask * (self.c * action + self.w)).sum(-1, keepdim=True)


C, W, MU, SIGMA = [1.0, -2.0], [0.5, 0.25], [0.3, -0.5], 0.8


def linear_loss(update, baseline="counterfactual"):
    return CoDeLoss(ConstantActor(MU), LinearCritic(C, W), n_agents=2, actor_update=update, baseline=baseline,
                    sigma=SIGMA, num_samples=2, use_state=False)


def uniform_batch(episodes, steps, seed):
    """Full-length episodes; the replayed actions are uniform on [-1, 1] (an old exploration policy)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.zeros(episodes, steps, 2, 1)
    is_init = torch.zeros(episodes, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    return TensorDict({
        ("agents", "observation"): obs, ("agents", "action"): torch.rand(episodes, steps, 2, 1, generator=g) * 2 - 1,
        "is_init": is_init, ("collector", "mask"): torch.ones(episodes, steps, dtype=torch.bool),
        "next": {("agents", "observation"): obs, ("agents", "reward"): torch.zeros(episodes, steps, 2, 1),
                 "terminated": torch.zeros(episodes, steps, 1, dtype=torch.bool)},
    }, batch_size=[episodes, steps])


def mean_actor_gradient(update, draws=8):
    grads_ = []
    for k in range(draws):
        loss = linear_loss(update)
        torch.manual_seed(100 + k)
        loss(uniform_batch(250, 100, seed=k))["loss_actor"].backward()
        grads_.append(loss.actor_network_params["mu"].grad.clone())
    return torch.stack(grads_).mean(0)


def expected_gradient():
    """d/d mu_i of -(1/n) E_{a~ ~ N(mu_i, sigma^2)}[c_i clip(a~, -1, 1)]: the clip passes the slope
    only where the draw lands inside the box."""
    normal = torch.distributions.Normal(0.0, 1.0)
    mu = torch.tensor(MU)
    inside = normal.cdf((1 - mu) / SIGMA) - normal.cdf((-1 - mu) / SIGMA)
    return -torch.tensor(C) * inside / 2


def test_on_policy_gradient_is_the_unbiased_score_function_estimate():
    expected = expected_gradient()
    on_policy = mean_actor_gradient("on_policy")  # 200000 draws per agent: a standard error of about 0.003
    torch.testing.assert_close(on_policy, expected, rtol=0, atol=0.015)
    # what a wrong sign, the unclipped slope or the replayed-action estimator would give is far off
    assert (on_policy + expected).abs().min() > 0.5
    assert (on_policy + torch.tensor(C) / 2).abs().max() > 0.05
    replayed = mean_actor_gradient("stochastic")
    assert (replayed - expected).abs().max() > 0.15


def test_on_policy_advantage_is_q_of_the_clipped_draw_minus_the_baseline():
    """Default-action baseline, linear critic: A_i = Q(a~_i, a_{-i}) - Q(0, a_{-i}) = c_i clip(a~_i)."""
    loss = linear_loss("on_policy", baseline="default_action")
    td = uniform_batch(4, 5, seed=0)
    torch.manual_seed(7)
    out = loss(td)
    torch.manual_seed(7)
    draw = (torch.tensor(MU) + SIGMA * torch.randn(20, 2)).clamp(-1, 1)  # the loss's one random draw
    adv = torch.tensor(C) * draw
    torch.testing.assert_close(out["advantage_mean"], adv.mean())
    torch.testing.assert_close(out["advantage_std"], adv.std(unbiased=False))


@pytest.mark.parametrize("d", [1, 2])
def test_on_policy_update_trains_the_actor_only_and_draws_anew(d):
    loss, *_ = make_loss(d=d, actor_update="on_policy", normalize_advantage=True)
    td = make_batch(d=d)
    out = loss(td)
    actor_p = list(loss.actor_network_params.values(True, True))
    critic_p = list(loss.value_network_params.values(True, True))
    g = torch.autograd.grad(out["loss_actor"], actor_p + critic_p, allow_unused=True)
    assert all(x is None or x.abs().sum() == 0 for x in g[len(actor_p):])
    assert any(x is not None and x.abs().sum() > 0 for x in g[: len(actor_p)])
    assert not torch.equal(loss(td)["loss_actor"], out["loss_actor"])  # fresh draws on every update


def test_on_policy_options_are_checked():
    make_loss(actor_update="on_policy", normalize_advantage=True)  # allowed with the score-function updates
    with pytest.raises(ValueError, match="actor_update='ppo' is invalid; allowed: dpg, stochastic, on_policy"):
        make_loss(actor_update="ppo")
    with pytest.raises(ValueError, match="baseline_every=2 is invalid with actor_update='on_policy'"):
        make_loss(actor_update="on_policy", baseline_every=2)
    algo_config({"name": "code", "actor_update": "on_policy"}).check()
    with pytest.raises(ConfigError, match="algo.actor_update='ppo' is invalid; allowed: dpg | stochastic | on_policy"):
        algo_config({"name": "code", "actor_update": "ppo"}).check()


# ------------------------------------------------------------ the masked shift
def test_masked_shift_of_a_hand_made_critic():
    """Q = sum_j m_j (c_j a_j + w_j): masking j moves Q by c_j a_j + w_j; with the default action
    A_i = c_i a_i, with the counterfactual baseline (every draw 0.5) A_i = c_i (a_i - 0.5) + c_j a_j + w_j."""
    loss = MADDPGLoss(ConstantActor(MU), LinearCritic(C, W), n_agents=2, use_state=False)
    td = uniform_batch(4, 5, seed=3)
    a = td["agents", "action"].reshape(-1, 2)
    c, w = torch.tensor(C), torch.tensor(W)
    report = masked_shift(loss, td, num_samples=3, action_sampler=lambda shape, device, dtype: torch.full(shape, 0.5))
    assert report.steps == 20 and report.num_samples == 3
    q = (c * a + w).sum(-1)
    assert (report.q_mean == pytest.approx(float(q.mean()))
            and report.q_std == pytest.approx(float(q.std(unbiased=False))))
    move = c * a + w  # [N, j]
    assert report.shift == pytest.approx(move.abs().mean(0).tolist())
    assert report.shift_mean == pytest.approx((-move).mean(0).tolist())
    default = c * a
    assert report.advantage_std["default_action"] == pytest.approx(default.std(0, unbiased=False).tolist())
    assert report.advantage_mean["default_action"] == pytest.approx(default.mean(0).tolist())
    other = (c * a + w).flip(-1)  # agent j's term, seen from agent i
    counterfactual = c * (a - 0.5) + other
    assert report.advantage_std["counterfactual"] == pytest.approx(counterfactual.std(0, unbiased=False).tolist())
    assert report.advantage_mean["counterfactual"] == pytest.approx(counterfactual.mean(0).tolist())


def test_masked_shift_counts_valid_steps_only():
    loss, *_ = make_loss(actor_update="dpg")
    report = masked_shift(loss, make_batch(), num_samples=2)
    assert report.steps == sum(LENGTHS) and len(report.shift) == 3
    assert all(x > 0 for x in report.shift)  # an untrained critic still reads the mask bits
    with pytest.raises(ValueError, match="num_samples=0 is invalid"):
        masked_shift(loss, make_batch(), num_samples=0)
