"""IQL for continuous actions: independent DDPG learners on the shared team reward (or each on its own)."""

from __future__ import annotations

from torch import nn

from .agent_q import AgentQLoss

__all__ = ["IQLLoss"]


class IQLLoss(AgentQLoss):
    """Independent critics ``Q_i(o_i, a_i)``, each regressed on the team reward (no mixer).

    ``loss_value = mean_{t,i} (Q_i(o_i, a_i) - r_t - gamma (1 - terminated_t)
    Qbar_i(o'_i, mu_i(o'_i)))^2``: agent ``i``'s TD error involves only its own
    observation, action and value. ``loss_actor = -mean_{t,i} Q_i(o_i, mu_i(o_i)) +
    action_penalty * mean(mu^2)``. The critic's parameters may be shared (with an agent
    id, as :class:`code_torchrl.models.AgentCritic`); the learning problems stay
    independent. ``agent_rewards=True`` regresses each ``Q_i`` on agent ``i``'s own reward
    ``r_{t,i}`` instead of ``r_t`` (data with one reward per agent). See
    :class:`~code_torchrl.losses.agent_q.AgentQLoss` for the arguments.
    """

    def __init__(self, actor: nn.Module, critic: nn.Module, *, n_agents: int, gamma: float = 0.99,
                 action_penalty: float = 1e-3, value_loss: str = "l2", separate_losses: bool = False,
                 agent_rewards: bool = False):
        super().__init__(actor, critic, n_agents=n_agents, mixer=None, gamma=gamma, action_penalty=action_penalty,
                         value_loss=value_loss, separate_losses=separate_losses, agent_rewards=agent_rewards)
