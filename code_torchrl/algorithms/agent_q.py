"""What VDN and IQL share: per-agent critics ``Q_i(o_i, a_i)`` and the shared deterministic actor."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from code_torchrl.losses import AgentQLoss
from code_torchrl.models import AgentCritic

from .base import ExplorationConfig, OffPolicyConfig, TaskSpec
from .learner import Learner

__all__ = ["AgentQConfig"]


@dataclass
class AgentQConfig(OffPolicyConfig):
    """An :class:`~code_torchrl.losses.AgentQLoss` learner; ``loss_class`` says which."""

    loss_class: ClassVar[type[AgentQLoss]]

    def build(self, task: TaskSpec, exploration: ExplorationConfig) -> Learner:
        actor, explore = self.actor_and_exploration(task, exploration)
        critic = AgentCritic(task.n_agents, task.obs_dim, hidden_size=self.critic_hidden,
                             features=self.critic_input(task))
        loss = self.loss_class(actor, critic, n_agents=task.n_agents, gamma=self.gamma,
                               action_penalty=self.action_penalty)
        return self.learner(actor, explore, loss)
