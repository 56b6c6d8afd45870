"""Shapley Q (SQDDPG, ``algo=shapley``): the marginal contribution critic over sampled coalitions."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from code_torchrl.errors import check
from code_torchrl.losses import ShapleyLoss
from code_torchrl.models import ShapleyCritic

from .base import ExplorationConfig, OffPolicyConfig, TaskSpec, register_algorithm
from .learner import Learner

__all__ = ["ShapleyConfig"]


@register_algorithm
@dataclass
class ShapleyConfig(OffPolicyConfig):
    """:class:`~code_torchrl.losses.ShapleyLoss`: ``num_permutations`` sampled orderings, or
    every coalition with its Shapley weight (``exact_shapley``)."""

    name: str = "shapley"
    num_permutations: int = 5
    # true: every coalition with its Shapley weight (n 2^(n-1) critic rows per step, no sampling
    # noise); false: num_permutations sampled orderings (n M rows); null: exact where it takes
    # no more rows than sampling, 2^(n-1) <= M (with M = 5: up to 3 UAVs)
    exact_shapley: Optional[bool] = None

    def check(self) -> None:
        super().check()
        check(self.num_permutations > 0, "algo.num_permutations", self.num_permutations, "> 0")

    def exact(self, n_agents: int) -> bool:
        """Whether the learner of ``n_agents`` uses every coalition (``exact_shapley``, or its rule at null)."""
        if self.exact_shapley is not None:
            return self.exact_shapley
        return 2 ** (n_agents - 1) <= self.num_permutations

    def build(self, task: TaskSpec, exploration: ExplorationConfig) -> Learner:
        actor, explore = self.actor_and_exploration(task, exploration)
        critic = ShapleyCritic(task.n_agents, task.obs_dim, task.state_dim, hidden_size=self.critic_hidden,
                               features=self.critic_input(task))
        loss = ShapleyLoss(actor, critic, n_agents=task.n_agents, num_permutations=self.num_permutations,
                           exact=self.exact(task.n_agents), gamma=self.gamma, action_penalty=self.action_penalty)
        return self.learner(actor, explore, loss)
