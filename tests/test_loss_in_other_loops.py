"""The losses in a TorchRL loop of someone else's: per-agent dones, flat transition batches,
``in_keys`` that ``select`` can use, critics of the wrong kind and value estimators said plainly."""
from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.objectives import ValueEstimators

from code_torchrl.losses import AgentQLoss, CoDeLoss, VDNLoss
from code_torchrl.models import AgentCritic, GRUActor
from test_loss_code import OBS, S, V, make_batch, make_loss

pytestmark = pytest.mark.usefixtures("seeded_quiet_losses")


def test_per_agent_terminated_gives_the_same_loss_as_the_team_one():
    loss, _, _ = make_loss(n=3, actor_update="dpg")
    td = make_batch(n=3)
    per_agent = td.clone()
    per_agent["next", "agents", "terminated"] = (td["next", "terminated"].unsqueeze(-2)
                                                 .expand(*td.batch_size, 3, 1).clone())
    del per_agent["next", "terminated"]
    loss.set_keys(terminated=("agents", "terminated"))
    torch.manual_seed(0)
    out = loss(per_agent)
    loss.set_keys(terminated="terminated")
    torch.manual_seed(0)
    ref = loss(td)
    for key in ("loss_value", "loss_actor", "td_error"):
        torch.testing.assert_close(out[key], ref[key])


def test_flat_transitions_are_one_step_episodes():
    loss, _, _ = make_loss(n=3, actor_update="dpg")
    td = make_batch(n=3)
    flat = td[td["collector", "mask"]]  # [B] valid transitions, as a plain replay buffer samples them
    assert flat.batch_dims == 1
    torch.manual_seed(0)
    out = loss(flat)
    torch.manual_seed(0)
    ref = loss(flat.unsqueeze(1))
    for key in ("loss_value", "loss_actor"):
        assert torch.isfinite(out[key]) and torch.equal(out[key], ref[key])


def test_coma_refuses_flat_transitions_in_one_line():
    from test_loss_comparisons import coma_batch, make

    loss, _, _ = make("coma")
    with pytest.raises(ValueError, match=r"expects an episode batch \[E, T\] of whole episodes; got batch_size \(5,\)"):
        loss(coma_batch()[0, :5])


def test_in_keys_select_what_the_loss_needs():
    loss, _, _ = make_loss(n=3, actor_update="dpg")
    assert ("next", "done") not in loss.in_keys  # never read
    td = make_batch(n=3)
    flat = td[td["collector", "mask"]].exclude(("collector", "mask"), "is_init")
    with pytest.raises(KeyError):
        flat.select(*loss.in_keys)  # the default keys include the padding mask
    loss.set_keys(mask=None, is_init=None)  # data without padding or episode starts
    assert ("collector", "mask") not in loss.in_keys and "is_init" not in loss.in_keys
    out = loss(flat.select(*loss.in_keys))
    assert torch.isfinite(out["loss_value"])
    loss.set_keys(reward=None)  # for the other keys None restores the default, as in TorchRL
    assert loss.tensor_keys.reward == ("agents", "reward") and loss.tensor_keys.mask is None


def test_tensordict_module_critics_need_one_in_key_and_are_refused_where_unsupported():
    from test_loss_comparisons import make

    actor = GRUActor(OBS, 3)
    two_keys = TensorDictModule(torch.nn.Bilinear(4, 4, 1), in_keys=["x", "y"], out_keys=["q"])
    with pytest.raises(TypeError, match=r"needs exactly one in_key \(it receives \[\*, n, D \+ d \+ 1"):
        CoDeLoss(actor, two_keys, n_agents=3)
    one_key = TensorDictModule(torch.nn.Linear(V * 8 + 1, 1), in_keys=["critic_in"], out_keys=["q"])
    assert VDNLoss(actor, one_key, n_agents=3).td_critic
    _, _, shapley_critic = make("shapley")
    with pytest.raises(TypeError, match=r"ShapleyLoss: the critic is a TensorDictModule .*allowed: an nn.Module"):
        type(make("shapley")[0])(actor, TensorDictModule(shapley_critic, in_keys=["x"], out_keys=["q"]), n_agents=3)


@pytest.mark.parametrize("centralised", [True, False])
def test_a_tensordict_critic_of_the_wrong_width_is_refused_naming_the_width_handed_over(centralised):
    """CoDe hands each agent's observation, action, mask bit and the state (D + d + 1 + S), VDN the
    observation and action (D + d): a critic built for another width is refused in one line."""
    from torchrl.modules import MultiAgentMLP

    actor, batch = GRUActor(OBS, 3), make_batch(n=3)
    width = V * 8 + (2 + S if centralised else 1)
    wrong = MultiAgentMLP(width - 1, 1, 3, centralized=centralised, share_params=True, depth=1, num_cells=8)
    critic = TensorDictModule(wrong, in_keys=["critic_in"], out_keys=["q"])
    loss = CoDeLoss(actor, critic, n_agents=3, num_samples=2) if centralised else VDNLoss(actor, critic, n_agents=3)
    with pytest.raises(ValueError) as err:
        loss(batch)
    message = str(err.value)
    assert "\n" not in message
    assert f"width {width - 1}, but the loss hands it width {width}" in message
    right = MultiAgentMLP(width, 1, 3, centralized=centralised, share_params=True, depth=1, num_cells=8)
    loss = type(loss)(actor, TensorDictModule(right, in_keys=["critic_in"], out_keys=["q"]), n_agents=3)
    assert torch.isfinite(loss(batch)["loss_value"])
    plain = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(width + 3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1)),
                             in_keys=["critic_in"], out_keys=["q"])
    with pytest.raises(ValueError, match=f"width {width + 3}, but the loss hands it width {width}"):
        type(loss)(actor, plain, n_agents=3)(batch)


def test_td_lambda_estimator_sets_lambda_returns_and_others_say_why_not():
    loss, _, _ = make_loss(n=3)
    assert loss.make_value_estimator(ValueEstimators.TDLambda, lmbda=0.7, gamma=0.9) is loss
    assert (loss.lambda_return, loss.gamma) == (0.7, 0.9)
    assert loss.make_value_estimator(ValueEstimators.TD0).lambda_return == 0.0
    with pytest.raises(ValueError, match="lmbda=1.5 is invalid"):
        loss.make_value_estimator(ValueEstimators.TDLambda, lmbda=1.5)
    with pytest.raises(NotImplementedError,
                       match="allowed: ValueEstimators.TD0 .* Why: the TD target needs the next joint action"):
        loss.make_value_estimator(ValueEstimators.GAE)
    with pytest.raises(NotImplementedError, match="Why"):
        VDNLoss(GRUActor(OBS, 3), AgentCritic(3, V * 8), n_agents=3).make_value_estimator(ValueEstimators.TDLambda)


def test_iql_can_learn_from_each_agents_own_reward():
    from code_torchrl.losses import IQLLoss

    def iql(**kw):
        torch.manual_seed(1)
        return IQLLoss(GRUActor(OBS, 3), AgentCritic(3, V * 8), n_agents=3, **kw)

    td = make_batch(n=3)
    shifted = td.clone()
    shift = torch.tensor([0.0, 1.0, -1.0]).reshape(1, 1, 3, 1)  # the team reward (mean) stays the same
    shifted["next", "agents", "reward"] = (td["next", "agents", "reward"]
                                           + shift * td["collector", "mask"][..., None, None])
    team, own = iql(), iql(agent_rewards=True)
    assert torch.equal(team(td)["loss_value"], team(shifted)["loss_value"])  # the default averages
    torch.testing.assert_close(own(td)["loss_value"], team(td)["loss_value"])  # equal rewards: the same targets
    assert not torch.allclose(own(shifted)["loss_value"], team(shifted)["loss_value"])
    with pytest.raises(ValueError, match="agent_rewards=True is invalid with mixer='vdn'"):
        AgentQLoss(GRUActor(OBS, 3), AgentCritic(3, V * 8), n_agents=3, mixer="vdn", agent_rewards=True)
    with pytest.raises(ValueError, match=r"needs one reward per agent \[E, T, n=3, 1\]"):
        own(td.set(("next", "agents", "reward"), td["next", "agents", "reward"][..., :1, :]))
