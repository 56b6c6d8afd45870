"""COMA (``algo=coma``): a categorical actor over heading bins, trained on-policy."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from torchrl.objectives import HardUpdate

from code_torchrl.errors import check
from code_torchrl.losses import ComaLoss
from code_torchrl.models import ActorSpec, CategoricalExploration, ComaCritic, build_actor

from .base import AlgoConfig, ExplorationConfig, TaskSpec, register_algorithm
from .learner import Learner

__all__ = ["ComaConfig"]


@register_algorithm
@dataclass
class ComaConfig(AlgoConfig):
    """:class:`~code_torchrl.losses.ComaLoss`: every collected batch is used once, right away."""

    name: str = "coma"
    n_bins: int = 11
    td_lambda: float = 0.8
    target_update_every: int = 200  # critic updates between hard copies of the target critic
    entropy_coef: float = 0.0

    on_policy: ClassVar[bool] = True

    def check(self) -> None:
        super().check()
        check(self.n_bins >= 2, "algo.n_bins", self.n_bins, ">= 2")
        check(0.0 <= self.td_lambda <= 1.0, "algo.td_lambda", self.td_lambda, "[0, 1]")
        check(self.target_update_every >= 1, "algo.target_update_every", self.target_update_every, ">= 1")

    def actor_spec(self, task: TaskSpec) -> ActorSpec:
        return ActorSpec(obs_shape=task.obs_shape, n_agents=task.n_agents, hidden=self.hidden,
                         features=self.actor_features, n_bins=self.n_bins)

    def build(self, task: TaskSpec, exploration: ExplorationConfig) -> Learner:
        actor = build_actor(self.actor_spec(task))
        explore = CategoricalExploration(actor.bins, eps_init=exploration.eps_start, eps_end=exploration.eps_end,
                                         annealing_episodes=exploration.anneal_episodes, logits_key=actor.out_key)
        critic = ComaCritic(task.n_agents, task.obs_dim, task.state_dim, self.n_bins, hidden_size=self.critic_hidden)
        loss = ComaLoss(actor, critic, n_agents=task.n_agents, n_bins=self.n_bins, gamma=self.gamma,
                        td_lambda=self.td_lambda, entropy_coef=self.entropy_coef)
        # TorchRL's HardUpdate copies on every (interval + 1)-th step
        updater = HardUpdate(loss, value_network_update_interval=self.target_update_every - 1)
        return Learner.assemble(actor, explore, loss, {"actor": self.actor_lr, "critic": self.critic_lr},
                                self.grad_clip, updater, on_policy=True)
