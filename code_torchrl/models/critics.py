"""Critics of the paper's layout: one dense branch per input, concatenated, then a joint head.

Paper, "Network Design": ``Linear(., 32) + ReLU`` for each of the global state, the joint
observation and the joint action, concatenated, ``Linear(96, 256) + ReLU -> Linear(256, 1)``.
:class:`BranchCritic` is that layout for any inputs; the critics below only say which
inputs they take. Leading dimensions only need to broadcast between inputs: the first
dense layer is applied per branch, so a shared state/observation part is computed once
for ``C`` counterfactual actions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .actors import heading_bins

__all__ = [
    "BranchCritic",
    "CentralCritic",
    "CriticEnsemble",
    "AgentCritic",
    "ShapleyCritic",
    "ComaCritic",
    "COMA_OWN_ACTIONS",
    "StateValueCritic",
    "AgentValueCritic",
    "per_agent_features",
    "agent_one_hot",
    "upgrade_central_critic_keys",
]


def per_agent_features(features: nn.Module | None, observation: torch.Tensor,
                       n_agents: int | None = None) -> torch.Tensor:
    """``features`` applied to each agent's observation before a critic's own layers (as is for ``None``).

    ``observation`` is the joint one ``[*, n * D]`` when ``n_agents`` is given (-> ``[*, n * F]``),
    else one agent's ``[*, D]`` (-> ``[*, F]``); ``features.obs_shape`` (e.g. ``(V, 4, 2)``)
    unflattens each ``D``. Every critic calls it, so all of them see what the actor sees.
    """
    if features is None:
        return observation
    if n_agents is None:
        return features(observation.unflatten(-1, features.obs_shape))
    return features(observation.unflatten(-1, (n_agents, *features.obs_shape))).flatten(-2)


def _agent_input_dim(features: nn.Module | None, obs_dim: int) -> int:
    return features.out_dim if features is not None else int(obs_dim)


def _joint_of_branches(joint: nn.Linear, embeddings: Sequence[torch.Tensor], branch_size: int) -> torch.Tensor:
    """``joint(cat(embeddings, -1))`` without materialising the broadcast concatenation."""
    weights = joint.weight.split(branch_size, dim=1)
    h = joint.bias
    for w, e in zip(weights, embeddings):
        h = h + F.linear(e, w)
    return h


def _joint_head(joint: nn.Linear, out: nn.Linear, embeddings: Sequence[torch.Tensor], branch_size: int,
                chunk_rows: int = 4096) -> torch.Tensor:
    """``out(relu(joint(cat(embeddings))))``, with a cache-sized chunked path for counterfactual batches.

    Baselines evaluate ``C`` joint actions per step without gradients: the shared part is
    ``[..., 1, H]`` and only the action part ``[..., C, H]`` differs. The generic path
    materialises several ``[..., C, H]`` temporaries (memory-bound); this one gives the same values.
    """
    *shared, last = embeddings
    if torch.is_grad_enabled() or last.ndim < 2 or not shared or out.out_features != 1:
        return out(F.relu(_joint_of_branches(joint, embeddings, branch_size)))
    weights = joint.weight.split(branch_size, dim=1)
    pre = joint.bias
    for w, e in zip(weights[:-1], shared):
        pre = pre + F.linear(e, w)
    lead = torch.broadcast_shapes(pre.shape[:-1], last.shape[:-1])
    if pre.ndim < 2 or pre.shape[-2] != 1 or tuple(lead[:-1]) != tuple(pre.shape[:-2]):
        return out(F.relu(_joint_of_branches(joint, embeddings, branch_size)))
    C = lead[-1]
    pre = pre.reshape(-1, 1, pre.shape[-1])
    act = last.expand(*lead, last.shape[-1]).reshape(pre.shape[0], C, -1)
    w_act, w_out, b_out = weights[-1].t(), out.weight[0], out.bias
    result = act.new_empty(pre.shape[0], C)
    step = max(1, chunk_rows // max(C, 1))
    for start in range(0, pre.shape[0], step):
        h = torch.matmul(act[start:start + step], w_act)
        h.add_(pre[start:start + step]).relu_()
        torch.add(torch.matmul(h, w_out), b_out, out=result[start:start + step])
    return result.reshape(*lead, 1)


class BranchCritic(nn.Module):
    """``Linear(d_k, branch_size) + ReLU`` per input, concatenated, ``Linear(., hidden_size) + ReLU
    -> Linear(hidden_size, out_dim)``; :meth:`branches_forward` takes the inputs in ``in_dims`` order.

    ``depth = k > 1`` adds ``k - 1`` more ``Linear(hidden_size, hidden_size) + ReLU`` before the
    output: the paper's critic has one, so its action and observation meet in a single ReLU
    layer, which is where whether an action leads into an obstacle must be decided.
    """

    def __init__(self, in_dims: Sequence[int], out_dim: int = 1, *, branch_size: int = 32, hidden_size: int = 256,
                 depth: int = 1):
        super().__init__()
        if not isinstance(depth, int) or depth < 1:
            raise ValueError(f"depth={depth!r} is invalid; expected an int >= 1")
        if not in_dims or any(int(d) < 1 for d in in_dims):
            raise ValueError(f"in_dims={list(in_dims)!r} is invalid; expected positive input sizes")
        self.branch_size = int(branch_size)
        self.branches = nn.ModuleList(nn.Linear(int(d), self.branch_size) for d in in_dims)
        self.joint = nn.Linear(len(in_dims) * self.branch_size, hidden_size)
        self.deeper = nn.ModuleList(nn.Linear(hidden_size, hidden_size) for _ in range(depth - 1))
        self.out = nn.Linear(hidden_size, int(out_dim))

    def branches_forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if len(inputs) != len(self.branches):
            raise ValueError(f"expected {len(self.branches)} inputs, got {len(inputs)}")
        embeddings = [F.relu(branch(x)) for branch, x in zip(self.branches, inputs)]
        if not self.deeper:
            return _joint_head(self.joint, self.out, embeddings, self.branch_size)
        h = F.relu(_joint_of_branches(self.joint, embeddings, self.branch_size))
        for layer in self.deeper:
            h = F.relu(layer(h))
        return self.out(h)

    @staticmethod
    def _with_state(state: torch.Tensor | None, has_state: bool, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
        if not has_state:
            return inputs
        if state is None:
            raise ValueError("this critic was built with a state branch: pass state [*, S]")
        return [state, *inputs]


class CentralCritic(BranchCritic):
    """Centralised critic ``Q_tot = f_w(s, o, a)`` (CoDe, Naive Default, MADDPG).

    ``forward(state [*, S] | None, observation [*, n * obs_dim], action [*, n],
    action_mask [*, n] | None) -> [*, 1]``; with ``action_dim = d > 1`` the joint action is
    ``[*, n, d]``, the mask still one bit per agent. The action branch takes ``[action,
    mask]``: a masked action is 0 *and* has mask bit 0, since 0 is also the real action
    "straight ahead" (``None``: every action present). ``state_dim=None`` or 0 drops the
    state branch; ``features`` maps each agent's observation first (e.g. ego-frame features);
    ``depth`` as for :class:`BranchCritic`. ``margins`` (e.g.
    :class:`~code_torchrl.models.StepMarginFeatures`) maps ``(state, action)`` to inputs
    appended to the action branch (they vary with the action as it does).
    """

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        state_dim: int | None,
        *,
        branch_size: int = 32,
        hidden_size: int = 256,
        features: nn.Module | None = None,
        action_dim: int = 1,
        depth: int = 1,
        margins: nn.Module | None = None,
    ):
        if int(n_agents) < 1 or int(obs_dim) < 1:
            raise ValueError(f"n_agents={n_agents!r}, obs_dim={obs_dim!r} are invalid; need ints >= 1")
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim={action_dim!r} is invalid; expected an int >= 1")
        n, state_dim = int(n_agents), int(state_dim) if state_dim else 0
        if margins is not None and (action_dim != 1 or not state_dim):
            raise ValueError(f"margins need a scalar action and a state branch; got action_dim={action_dim!r}, "
                             f"state_dim={state_dim!r}")
        obs_in = n * _agent_input_dim(features, obs_dim)
        action_in = (action_dim + 1) * n + (margins.out_dim if margins is not None else 0)
        super().__init__([state_dim] * bool(state_dim) + [obs_in, action_in],
                         branch_size=branch_size, hidden_size=hidden_size, depth=depth)
        self.n_agents, self.obs_dim, self.action_dim, self.state_dim = n, int(obs_dim), action_dim, state_dim
        self.features = features
        self.margins = margins

    def forward(
        self,
        state: torch.Tensor | None,
        observation: torch.Tensor,
        action: torch.Tensor,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if self.action_dim > 1:
            if tuple(action.shape[-2:]) != (self.n_agents, self.action_dim):
                raise ValueError(
                    f"action of shape {tuple(action.shape)} does not end with [n={self.n_agents}, d={self.action_dim}]"
                )
            if action_mask is None:
                action_mask = action.new_ones(action.shape[:-1])
            action = action.flatten(-2)  # [*, n * d]: agent 0's components, then agent 1's, ...
        elif action_mask is None:
            action_mask = torch.ones_like(action)
        a = torch.cat([action, action_mask.to(action.dtype)], -1)
        if self.margins is not None:
            if state is None:
                raise ValueError("this critic sees the step margins of the action: pass state [*, S]")
            margins = self.margins(state, action * action_mask.to(action.dtype))
            a = torch.cat([a.expand(*margins.shape[:-1], a.shape[-1]), margins], -1)
        observation = per_agent_features(self.features, observation, self.n_agents)
        return self.branches_forward(*self._with_state(state, bool(self.state_dim), [observation, a]))


def upgrade_central_critic_keys(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A state dict of a checkpoint from before :class:`CentralCritic` shared :class:`BranchCritic`
    (``state_branch``, ``obs_branch``, ``action_branch``) under today's ``branches.<i>`` names."""
    out = {}
    for key, value in state.items():
        for name in ("state_branch", "obs_branch", "action_branch"):
            head, sep, tail = key.partition(f"{name}.")
            if sep and (not head or head.endswith(".")):
                order = ["obs_branch", "action_branch"]
                if f"{head}state_branch.weight" in state:
                    order.insert(0, "state_branch")
                key = f"{head}branches.{order.index(name)}.{tail}"
                break
        out[key] = value
    return out


class CriticEnsemble(nn.Module):
    """``k`` independently initialised critics on the same inputs (TD3's twin critics for ``k = 2``).

    ``forward(*inputs, member=None) -> [*, k]`` (one column per member) or ``[*, 1]`` of one
    member; losses read ``n_members`` to take the minimum in their TD targets.
    """

    def __init__(self, critics: Sequence[nn.Module]):
        super().__init__()
        if len(critics) < 1:
            raise ValueError("CriticEnsemble needs at least one critic")
        self.members = nn.ModuleList(critics)
        self.n_members = len(self.members)

    def forward(self, *inputs, member: int | None = None) -> torch.Tensor:
        if member is not None:
            return self.members[member](*inputs)
        return torch.cat([critic(*inputs) for critic in self.members], -1)


def agent_one_hot(n_agents: int, like: torch.Tensor) -> torch.Tensor:
    """``[n, n]`` identity: row ``i`` is agent ``i``'s one-hot id (dtype/device of ``like``)."""
    return torch.eye(n_agents, dtype=like.dtype, device=like.device)


class AgentCritic(BranchCritic):
    """Per-agent critic ``Q_i(o_i, a_i)`` with parameters shared by the agents (VDN, IQL).

    ``forward(observation [*, n, D], action [*, n]) -> [*, n]``; branches: the agent's own
    observation (through ``features`` first, e.g. ego-frame features) with its one-hot id
    (``agent_id=True``, so shared parameters can still specialise, as FACMAC's critics), and
    its own action.
    """

    def __init__(self, n_agents: int, obs_dim: int, *, agent_id: bool = True, branch_size: int = 32,
                 hidden_size: int = 256, features: nn.Module | None = None):
        self.n_agents, self.obs_dim, self.agent_id = int(n_agents), int(obs_dim), bool(agent_id)
        obs_in = _agent_input_dim(features, obs_dim)
        super().__init__([obs_in + (self.n_agents if agent_id else 0), 1],
                         branch_size=branch_size, hidden_size=hidden_size)
        self.features = features

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = per_agent_features(self.features, observation)
        if self.agent_id:
            ids = agent_one_hot(self.n_agents, x).expand(*x.shape[:-1], self.n_agents)
            x = torch.cat([x, ids], -1)
        return self.branches_forward(x, action.unsqueeze(-1)).squeeze(-1)


class ShapleyCritic(BranchCritic):
    """Marginal-contribution critic ``Phi_i(s, o, a_{C+i})`` of Shapley Q (SQDDPG).

    ``forward(state [*, S] | None, observation [*, n * D], action [*, n], action_mask [*, n],
    agent [*, n]) -> [*, 1]``; the last branch takes ``[action * mask, mask, agent one-hot]``
    (outside ``C + {i}``: action 0 *and* mask bit 0). ``state_dim=None`` drops the state branch;
    ``features`` maps each agent's part of the joint observation first.
    """

    def __init__(self, n_agents: int, obs_dim: int, state_dim: int | None, *, branch_size: int = 32,
                 hidden_size: int = 256, features: nn.Module | None = None):
        self.n_agents, self.obs_dim = int(n_agents), int(obs_dim)
        self.state_dim = int(state_dim) if state_dim else 0
        obs_in = self.n_agents * _agent_input_dim(features, obs_dim)
        dims = ([self.state_dim] if self.state_dim else []) + [obs_in, 3 * self.n_agents]
        super().__init__(dims, branch_size=branch_size, hidden_size=hidden_size)
        self.features = features

    def forward(self, state, observation, action, action_mask, agent) -> torch.Tensor:
        mask = action_mask.to(action.dtype)
        a, m, ag = torch.broadcast_tensors(action * mask, mask, agent.to(action.dtype))
        observation = per_agent_features(self.features, observation, self.n_agents)
        return self.branches_forward(*self._with_state(state, bool(self.state_dim),
                                                       [observation, torch.cat([a, m, ag], -1)]))


#: how :class:`ComaCritic` represents agent ``i``'s own bin (``algo.critic_own_action``)
COMA_OWN_ACTIONS = ("heads", "input")


class ComaCritic(BranchCritic):
    """COMA's critic ``Q_i(s, o, u_{-i}, .)``: one value per bin of agent ``i``.

    ``forward(state [*, S] | None, observation [*, n * D], others [*, n * U], agent [*, n])
    -> [*, U]``; :meth:`action_inputs` builds ``others`` (every agent's one-hot bin, agent
    ``i``'s own row zeroed) and ``agent`` for all agents at once; ``features`` maps each
    agent's part of the joint observation first.

    ``own_action`` says how agent ``i``'s own bin enters:

    * ``"heads"`` (pymarl's COMA critic): one output per bin. Each output is regressed only on
      the steps that took its bin (about ``1 / U`` of them), so on small on-policy batches every
      bin's level carries its own sampling error, shared by all states; the advantage passes
      that error to the actor as a state-independent preference for some bins.
    * ``"input"``: agent ``i``'s bin centre (``heading_bins(n_bins)``, the action the env flies)
      is one more input of the action branch and the critic has one output, evaluated at every
      bin. Every step then trains the values of all bins through the shared weights, and
      neighbouring headings get neighbouring values, as in the critics of the continuous learners.
    """

    def __init__(self, n_agents: int, obs_dim: int, state_dim: int | None, n_bins: int, *,
                 branch_size: int = 32, hidden_size: int = 256, features: nn.Module | None = None,
                 own_action: str = "heads"):
        if own_action not in COMA_OWN_ACTIONS:
            raise ValueError(f"own_action={own_action!r} is invalid; allowed: {' | '.join(COMA_OWN_ACTIONS)}")
        self.n_agents, self.obs_dim, self.n_bins = int(n_agents), int(obs_dim), int(n_bins)
        self.state_dim = int(state_dim) if state_dim else 0
        self.own_action = own_action
        own_input = own_action == "input"
        obs_in = self.n_agents * _agent_input_dim(features, obs_dim)
        dims = ([self.state_dim] if self.state_dim else []) + [obs_in, self.n_agents * (self.n_bins + 1) + own_input]
        super().__init__(dims, out_dim=1 if own_input else self.n_bins, branch_size=branch_size,
                         hidden_size=hidden_size)
        self.features = features
        if own_input:
            self.register_buffer("bins", heading_bins(self.n_bins), persistent=False)

    def action_inputs(self, index: torch.Tensor, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """``index [*, n]`` chosen bins -> ``(others [*, n (agent i), n * U], agent [n, n])``."""
        n, U = self.n_agents, self.n_bins
        onehot = F.one_hot(index, U).to(dtype)  # [*, n, U]
        keep = 1 - torch.eye(n, dtype=dtype, device=index.device)  # [i, j]
        others = onehot.unsqueeze(-3) * keep.unsqueeze(-1)  # [*, i, j, U]
        return others.flatten(-2), torch.eye(n, dtype=dtype, device=index.device)

    def forward(self, state, observation, others, agent) -> torch.Tensor:
        lead = torch.broadcast_shapes(others.shape[:-1], agent.shape[:-1])
        a = torch.cat([others.expand(*lead, -1), agent.to(others.dtype).expand(*lead, -1)], -1)
        observation = per_agent_features(self.features, observation, self.n_agents)
        if self.own_action == "heads":
            return self.branches_forward(*self._with_state(state, bool(self.state_dim), [observation, a]))
        # one row per bin: [*, U, F + 1]; the state and observation broadcast over the bins
        U = self.n_bins
        own = self.bins.to(a.dtype).unsqueeze(-1).expand(*lead, U, 1)
        a = torch.cat([a.unsqueeze(-2).expand(*lead, U, a.shape[-1]), own], -1)
        state = None if state is None else state.unsqueeze(-2)
        inputs = self._with_state(state, bool(self.state_dim), [observation.unsqueeze(-2), a])
        return self.branches_forward(*inputs).squeeze(-1)


def _agent_rows(features: nn.Module | None, observation: torch.Tensor, obs_ndim: int) -> torch.Tensor:
    """Each agent's observation ``[*, n, *obs_shape]`` through ``features`` -> ``[*, n, F]``."""
    return per_agent_features(features, observation.flatten(-obs_ndim))


class StateValueCritic(BranchCritic):
    """MAPPO's centralised value ``V(s, o_1..o_n)`` of the team, one copy per agent.

    ``forward(state [*, S] | None, observation [*, n, *obs_shape]) -> [*, n, 1]``: the team
    shares one reward, so there is one value; it is repeated along the agent dimension so that
    each UAV's advantage sits beside its own log-probability (TorchRL's multi-agent layout).
    Branches: the global state and the joint observation, each agent's part through
    ``features`` first. ``state_dim=None`` or 0 drops the state branch.
    """

    def __init__(self, n_agents: int, obs_shape: Sequence[int], state_dim: int | None, *, branch_size: int = 32,
                 hidden_size: int = 256, features: nn.Module | None = None):
        self.n_agents, self.obs_shape = int(n_agents), tuple(int(s) for s in obs_shape)
        self.state_dim = int(state_dim) if state_dim else 0
        obs_in = self.n_agents * _agent_input_dim(features, math.prod(self.obs_shape))
        super().__init__([self.state_dim] * bool(self.state_dim) + [obs_in], branch_size=branch_size,
                         hidden_size=hidden_size)
        self.features = features

    def forward(self, state: torch.Tensor | None, observation: torch.Tensor) -> torch.Tensor:
        joint = _agent_rows(self.features, observation, len(self.obs_shape)).flatten(-2)
        value = self.branches_forward(*self._with_state(state, bool(self.state_dim), [joint]))
        return value.unsqueeze(-2).expand(*value.shape[:-1], self.n_agents, 1)


class AgentValueCritic(BranchCritic):
    """IPPO's per-agent value ``V(o_i)``, parameters shared by the agents.

    ``forward(observation [*, n, *obs_shape]) -> [*, n, 1]``; one branch: the agent's own
    observation through ``features``, with its one-hot id (``agent_id=True``, as
    :class:`AgentCritic`), so each UAV is valued from what it senses alone.
    """

    def __init__(self, n_agents: int, obs_shape: Sequence[int], *, agent_id: bool = True, branch_size: int = 32,
                 hidden_size: int = 256, features: nn.Module | None = None):
        self.n_agents, self.obs_shape, self.agent_id = int(n_agents), tuple(int(s) for s in obs_shape), bool(agent_id)
        obs_in = _agent_input_dim(features, math.prod(self.obs_shape)) + (self.n_agents if agent_id else 0)
        super().__init__([obs_in], branch_size=branch_size, hidden_size=hidden_size)
        self.features = features

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        x = _agent_rows(self.features, observation, len(self.obs_shape))
        if self.agent_id:
            x = torch.cat([x, agent_one_hot(self.n_agents, x).expand(*x.shape[:-1], self.n_agents)], -1)
        return self.branches_forward(x)
