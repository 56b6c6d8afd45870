"""A swarm-size-independent centralised critic (``algo.critic_encoder=set``).

:class:`~code_torchrl.models.CentralCritic` reads the global state ``[6n + 4m]``, the joint
observation ``[n * V * 8]`` and the joint action ``[2n]`` through dense branches, so its
weights fix ``n`` and ``m`` and a critic trained on one swarm cannot value another. Here
every agent is one element of a set: its observation (through a
:class:`~code_torchrl.models.SetEncoder` of the critic's own), its action and its mask bit
go through one shared MLP, a pooling over the agents joins them, and a shared head values
the team from each agent's place in it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .set_encoder import SetEncoder

__all__ = ["CRITIC_ENCODERS", "SetCritic"]

#: ``algo.critic_encoder``: "flat" is :class:`~code_torchrl.models.CentralCritic` (its weights fix n
#: and m), "set" is :class:`SetCritic` (the same weights for any swarm)
CRITIC_ENCODERS = ("flat", "set")


class SetCritic(nn.Module):
    """Centralised critic ``Q_tot = mean_i Q_i`` whose weights do not depend on ``n`` or ``m``.

    ``forward(state [*, S] | None, observation [*, n * V * 8], action [*, n], action_mask [*, n]
    | None) -> [*, 1]``, the signature of :class:`~code_torchrl.models.CentralCritic` (vector
    actions ``[*, n, d]`` with ``action_dim = d``; the mask is one bit per agent, ``None``: all
    present); :meth:`agent_values` gives the ``[*, n]`` values before the mean.

    Per agent ``j``: ``e_j = SetEncoder(o_j)`` (``[3 width]``, separate weights from the actor's),
    ``phi_j = MLP(e_j, clock, a_j * m_j, m_j (, margins_j))`` (two ``width`` ReLU layers); then
    ``Q_i = head(phi_i, mean_j phi_j, max_j phi_j)`` (``Linear(3 width, hidden) + ReLU``,
    ``depth - 1`` more hidden layers, ``Linear(hidden, 1)``): per agent and equivariant in the
    others, so permuting the agents permutes the ``Q_i`` and leaves ``Q_tot`` unchanged. The
    mean over the ``Q_i`` (not their sum) keeps the scale of ``Q_tot`` the team return's for
    every ``n``. A masked agent stays in the pool: it is still in the world, only its action is
    unknown (CoDe's coalitions marginalise actions, not UAVs), which its mask bit says.

    Pooling: a mean and a max over the agents, as the actor's :class:`SetEncoder` pools the
    sensed rows, rather than one self-attention layer. The counterfactual baseline asks for
    ``n (n - 1) K`` joint actions per step: the observation part of ``phi``'s first layer is
    computed once per step and only the action part per query, and mean/max cost ``O(n)`` per
    query where attention costs ``O(n^2)`` and two more projections. The max keeps the one
    agent in trouble (a near collision) that a mean over a large swarm dilutes.

    The global state is not read, except (``state_dim = 6n + 4m + 1``, the mission
    objective's ``observe_time``) its last entry, the share of the horizon left, which has
    no ``n``/``m`` layout and on which the value of the mission depends. What that drops:
    the absolute positions and velocities of obstacles no UAV senses (further than the
    sensing range from every UAV, or behind every aperture). Every UAV's own position,
    velocity and target are in its ego row, and a sensed obstacle's position is the sensing
    UAV's plus the relative one, so the rest of the state is still there. The dropped
    obstacles cannot enter this step's collision (they are beyond the sensing range) and no
    actor can react to them yet; they only make the critic's return later in the episode
    uncertain where the flat critic could foresee it, which is the price of valuing any
    swarm with one set of weights. ``margins`` (:class:`~code_torchrl.models.StepMarginFeatures`,
    ``algo.critic_margins``) read the whole state without weights: each agent's four step
    margins under its (mask-zeroed) action are appended to its ``phi`` input.
    """

    def __init__(
        self,
        n_agents: int,
        obs_shape: tuple[int, ...],
        n_obstacles: int,
        state_dim: int | None,
        *,
        width: int = 32,
        hidden_size: int = 256,
        action_dim: int = 1,
        depth: int = 1,
        margins: nn.Module | None = None,
    ):
        super().__init__()
        n, m = int(n_agents), int(n_obstacles)
        obs_shape = tuple(int(s) for s in obs_shape)
        if n < 1 or m < 0 or len(obs_shape) != 3 or obs_shape[1:] != (4, 2):
            raise ValueError(f"n_agents={n_agents!r}, n_obstacles={n_obstacles!r}, obs_shape={obs_shape!r} are "
                             "invalid; expected n >= 1, m >= 0 and (V, 4, 2)")
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim={action_dim!r} is invalid; expected an int >= 1")
        if not isinstance(depth, int) or depth < 1:
            raise ValueError(f"depth={depth!r} is invalid; expected an int >= 1")
        state_dim = int(state_dim) if state_dim else 0
        layout = 6 * n + 4 * m
        if state_dim not in (0, layout, layout + 1):
            raise ValueError(f"state_dim={state_dim!r} is invalid for {n} UAVs and {m} obstacles; allowed: 0, "
                             f"{layout} or {layout + 1} (the swarm env's state, with the clock)")
        if margins is not None and (action_dim != 1 or not state_dim):
            raise ValueError(f"margins need a scalar action and a state; got action_dim={action_dim!r}, "
                             f"state_dim={state_dim!r}")
        self.n_agents, self.n_obstacles, self.obs_shape = n, m, obs_shape
        self.action_dim, self.state_dim, self.width = action_dim, state_dim, int(width)
        self.clock = state_dim == layout + 1
        self.features = SetEncoder(n, self.width)
        self.margins = margins
        self.obs_in = self.features.out_dim + int(self.clock)  # the part of phi's input that no action changes
        action_in = action_dim + 1 + (4 if margins is not None else 0)
        self.phi_in = nn.Linear(self.obs_in + action_in, self.width)
        self.phi_out = nn.Linear(self.width, self.width)
        self.joint = nn.Linear(3 * self.width, int(hidden_size))
        self.deeper = nn.ModuleList(nn.Linear(int(hidden_size), int(hidden_size)) for _ in range(depth - 1))
        self.out = nn.Linear(int(hidden_size), 1)

    def forward(self, state: torch.Tensor | None, observation: torch.Tensor, action: torch.Tensor,
                action_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.agent_values(state, observation, action, action_mask).mean(-1, keepdim=True)

    def agent_values(self, state: torch.Tensor | None, observation: torch.Tensor, action: torch.Tensor,
                     action_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``Q_i [*, n]``, agent ``i``'s value of the team (leading dimensions broadcast as in :meth:`forward`)."""
        n, d = self.n_agents, self.action_dim
        if d > 1:
            if tuple(action.shape[-2:]) != (n, d):
                raise ValueError(f"action of shape {tuple(action.shape)} does not end with [n={n}, d={d}]")
            act = action
        else:
            if action.shape[-1] != n:
                raise ValueError(f"action of shape {tuple(action.shape)} does not end with [n={n}]")
            act = action.unsqueeze(-1)
        bit = (act.new_ones(act.shape[:-1]) if action_mask is None else action_mask.to(act.dtype)).unsqueeze(-1)
        if (self.clock or self.margins is not None) and state is None:
            raise ValueError("this critic reads the clock or the step margins from the state: pass state [*, S]")
        masked = act * bit
        act_in = [masked, bit.expand(*masked.shape[:-1], 1)]
        if self.margins is not None:
            margins = self.margins(state, masked.squeeze(-1)).unflatten(-1, (n, 4))  # [*, n, 4]
            lead = torch.broadcast_shapes(margins.shape[:-1], act.shape[:-1])
            act_in = [x.expand(*lead, x.shape[-1]) for x in (*act_in, margins)]
        a = torch.cat(act_in, -1)  # [*, n, d + 1 (+ 4)]

        obs = self.features(observation.unflatten(-1, (n, *self.obs_shape)))  # [*, n, 3 width]
        if self.clock:
            clock = state[..., -1:].unsqueeze(-2)  # [*, 1, 1]
            lead = torch.broadcast_shapes(obs.shape[:-1], clock.shape[:-1])
            obs = torch.cat([obs.expand(*lead, obs.shape[-1]), clock.expand(*lead, 1)], -1)
        # phi's first layer on cat(obs, a), the observation part once for all the queries of a step
        w_obs, w_act = self.phi_in.weight.split([self.obs_in, a.shape[-1]], dim=1)
        phi = F.relu(F.linear(obs, w_obs, self.phi_in.bias) + F.linear(a, w_act))
        phi = F.relu(self.phi_out(phi))  # [*, n, width]

        # the head on cat(phi_i, mean, max): the pooled part is the same for every agent i
        w_self, w_mean, w_max = self.joint.weight.split(self.width, dim=1)
        pooled = F.linear(phi.mean(-2), w_mean, self.joint.bias) + F.linear(phi.amax(-2), w_max)
        h = F.relu(F.linear(phi, w_self) + pooled.unsqueeze(-2))
        for layer in self.deeper:
            h = F.relu(layer(h))
        return self.out(h).squeeze(-1)
