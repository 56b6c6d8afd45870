"""Shapley Q-value deep deterministic policy gradient (SQDDPG, Wang et al., AAAI 2020).

The critic outputs the marginal contribution ``Phi_i(s, o, a_{C + i})`` of agent ``i``
to a coalition ``C``; the Shapley Q-value ``Q_i`` is its average over the coalitions
``C`` = "agents before ``i``" of random permutations of the agents (SQDDPG's Monte-Carlo
estimate), or its exact Shapley-weighted average over every coalition (``exact=True``).

Coalitions are passed around as ``(masks, weights)``: ``masks [*, C, n (agent i),
n (agent j)]`` is 1 where agent ``j`` is in ``C + {i}``, ``weights [*, C, n]`` sums to 1
over ``C`` for every ``i``. All coalitions of all agents go to the critic in one call.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives.utils import distance_loss

from .episode import EpisodeLoss
from .ops import check_loss_args, replace_agent_actions, td_target

__all__ = [
    "PermutationSampler",
    "random_permutations",
    "permutation_coalitions",
    "exact_coalitions",
    "ShapleyLoss",
]

#: ``sampler(batch_shape, n, num, device) -> [*batch_shape, num, n]`` permutations of ``range(n)``.
PermutationSampler = Callable[[torch.Size, int, int, torch.device], torch.Tensor]


def random_permutations(batch_shape, n: int, num: int, device=None) -> torch.Tensor:
    """``num`` uniform random permutations of the ``n`` agents per batch element (global RNG)."""
    return torch.rand(*batch_shape, num, n, device=device).argsort(-1)


def permutation_coalitions(permutations: torch.Tensor) -> torch.Tensor:
    """``[*, M, n]`` orderings -> masks ``[*, M, n (i), n (j)]`` of the coalitions ``C + {i}``.

    ``C`` = the agents before ``i`` in the permutation; ``mask[..., m, i, j] = 1`` iff
    ``j`` comes no later than ``i`` in permutation ``m``.
    """
    position = permutations.argsort(-1)  # position[..., j]: place of agent j
    return (position.unsqueeze(-2) <= position.unsqueeze(-1)).float()


def exact_coalitions(n: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Every coalition with its Shapley weight: ``(masks [C, n, n], weights [C, n])``, ``C = 2^(n-1)``.

    For agent ``i`` and subset ``S`` of the others (``c``-th by bitmask), ``masks[c, i]``
    marks ``S + {i}`` and ``weights[c, i] = |S|! (n - 1 - |S|)! / n!`` - the fraction of
    the ``n!`` permutations whose predecessors of ``i`` are exactly ``S``. Averaging the
    marginal contribution over all ``n!`` permutations therefore equals this weighted sum
    over ``n 2^(n-1)`` critic evaluations instead of ``n n!``.
    """
    C = 2 ** (n - 1)
    masks = torch.zeros(C, n, n)
    weights = torch.zeros(C, n)
    for i in range(n):
        others = [j for j in range(n) if j != i]
        for c in range(C):
            members = [others[b] for b in range(n - 1) if c >> b & 1]
            masks[c, i, members + [i]] = 1.0
            s = len(members)
            weights[c, i] = math.factorial(s) * math.factorial(n - 1 - s) / math.factorial(n)
    return masks.to(device), weights.to(device)


class ShapleyLoss(EpisodeLoss):
    """SQDDPG on padded whole-episode batches ``[E, T]`` with the shared recurrent actor.

    * ``Q_i(s, o, a) = sum_C w_{C,i} Phi_i(s, o, a masked to C + {i}, i)``: sampled mode
      draws ``num_permutations`` random orderings per step (``w = 1 / M``), exact mode
      uses :func:`exact_coalitions`; the critic (e.g.
      :class:`code_torchrl.models.ShapleyCritic`) gets actions outside ``C + {i}`` as 0
      with mask bit 0, and agent ``i``'s one-hot id.
    * ``loss_value = mean_t (r_t + gamma (1 - terminated_t) sum_i Qbar_i(s', o', mu(o'))
      - sum_i Q_i(s, o, a))^2`` with the target critic and the current actor's next
      actions (no target actor, as in the CoDe framework).
    * ``loss_actor = -mean_{t,i} Q_i(s, o, mu(o))``: all agents act with the current
      policy and the gradient flows through agent ``i``'s own action only.
    The same coalitions are used by the three terms of one batch.

    Args:
        actor: recurrent policy (``GRUActor``).
        critic: ``critic(state, joint_obs, action, action_mask, agent_one_hot) -> [*, 1]``
            with broadcastable leading dimensions.

    Keyword Args:
        n_agents: number of agents.
        num_permutations: ``M`` sampled orderings per step (SQDDPG: 5 on cooperative navigation).
        exact: use every coalition with its Shapley weight instead (cost ``n 2^(n-1)``).
        gamma, action_penalty, value_loss, use_state, separate_losses: as for
            :class:`~code_torchrl.losses.CoDeLoss`.
        permutation_sampler: ``sampler(batch_shape, n, M, device)``; defaults to
            :func:`random_permutations`.

    Output keys: ``loss_actor``, ``loss_value`` and detached ``q_tot`` (mean
    ``sum_i Q_i``), ``q_agent`` (mean ``Q_i``), ``td_error``.
    """

    out_keys = ["loss_actor", "loss_value", "q_tot", "q_agent", "td_error"]

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        *,
        n_agents: int,
        num_permutations: int = 5,
        exact: bool = False,
        gamma: float = 0.99,
        action_penalty: float = 0.0,
        value_loss: str = "l2",
        use_state: bool = True,
        separate_losses: bool = False,
        permutation_sampler: PermutationSampler | None = None,
    ):
        if not isinstance(num_permutations, int) or num_permutations < 1:
            raise ValueError(f"num_permutations={num_permutations!r} is invalid; allowed: an int >= 1")
        check_loss_args(n_agents=n_agents, gamma=gamma, action_penalty=action_penalty, value_loss=value_loss)
        super().__init__()
        self.n_agents = n_agents
        self.num_permutations = num_permutations
        self.exact = bool(exact)
        self.gamma = float(gamma)
        self.action_penalty = float(action_penalty)
        self.value_loss_type = value_loss
        self.uses_state = bool(use_state)
        self.permutation_sampler = permutation_sampler or random_permutations
        self._init_actor_critic(actor, critic, separate_losses)

    # ------------------------------------------------------------ coalitions
    def coalitions(self, batch_shape, device) -> tuple[torch.Tensor, torch.Tensor]:
        """``(masks, weights)`` for a batch: exact (shared by all rows) or freshly sampled per row."""
        n = self.n_agents
        if self.exact:
            return exact_coalitions(n, device)
        perms = self.permutation_sampler(torch.Size(batch_shape), n, self.num_permutations, device)
        masks = permutation_coalitions(perms)
        weights = masks.new_full((self.num_permutations, n), 1.0 / self.num_permutations)
        return masks, weights

    def shapley_values(
        self,
        params,
        state: torch.Tensor | None,
        joint_obs: torch.Tensor,
        action: torch.Tensor,
        coalitions: tuple[torch.Tensor, torch.Tensor],
        per_agent_actions: bool = False,
    ) -> torch.Tensor:
        """Shapley Q-values ``[*, n]`` from the critic with ``params``.

        ``action`` is one joint action ``[*, n]``, or with ``per_agent_actions`` one joint
        action per agent ``[*, n (i), n]`` (agent ``i``'s value uses row ``i``).
        ``coalitions = (masks [*, C, n, n] | [C, n, n], weights [*, C, n] | [C, n])``.
        """
        masks, weights = coalitions
        n = self.n_agents
        a = action.unsqueeze(-3) if per_agent_actions else action[..., None, None, :]
        st = None if state is None else state[..., None, None, :]
        ob = joint_obs[..., None, None, :]
        agent = torch.eye(n, dtype=joint_obs.dtype, device=joint_obs.device)
        phi = self._call_critic(params, st, ob, a, masks, agent).squeeze(-1)  # [*, C, n]
        return (phi * weights).sum(-2)

    # ------------------------------------------------------------------ loss
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        batch, loc, next_loc = self.compact_with_actor(self.checked_batch(tensordict))  # [N] valid steps
        obs_j, next_obs_j = batch.joint_observation(), batch.joint_next_observation()
        coal = self.coalitions(batch.mask.shape, obs_j.device)

        q_i = self.shapley_values(self.value_network_params, batch.state, obs_j, batch.action, coal)  # [N, n]
        q = q_i.sum(-1)
        with torch.no_grad():
            q_next = self.shapley_values(self.target_value_network_params, batch.next_state, next_obs_j, next_loc, coal)
            y = td_target(batch.reward, batch.terminated, q_next.sum(-1), self.gamma)
        loss_value = distance_loss(q, y, self.value_loss_type).mean()

        variants = replace_agent_actions(loc.detach(), loc)  # row i: a_i <- mu_i with gradient
        q_pi = self.shapley_values(self._cached_detached_value_params, batch.state, obs_j, variants, coal,
                                   per_agent_actions=True)
        loss_actor = -q_pi.mean()
        if self.action_penalty:
            loss_actor = loss_actor + self.action_penalty * loc.pow(2).mean()
        with torch.no_grad():
            out = {"q_tot": q.mean(), "q_agent": q_i.mean(), "td_error": (q - y).abs().mean()}
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, **out}, batch_size=[])
