"""COMA (``algo=coma``): a categorical actor over heading bins, trained on-policy."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Optional

from torchrl.objectives import HardUpdate

from code_torchrl.errors import check
from code_torchrl.losses import ComaLoss
from code_torchrl.models import COMA_OWN_ACTIONS, ActorSpec, CategoricalExploration, ComaCritic, build_actor

from .base import AlgoConfig, ExplorationConfig, TaskSpec, register_algorithm
from .learner import Learner

__all__ = ["ComaConfig"]


@register_algorithm
@dataclass
class ComaConfig(AlgoConfig):
    """:class:`~code_torchrl.losses.ComaLoss`: every collected batch is used right away, then dropped.

    A batch of ``k`` episodes gets ``ceil(k * updates_per_episode)`` critic steps, as many as
    the off-policy learners take for ``k`` episodes; the last ``actor_updates`` of them also
    step the actor (the critic first fits the batch, as in pymarl's COMA, which takes one
    critic step per time step and one actor step per batch).
    """

    name: str = "coma"
    n_bins: int = 11
    td_lambda: float = 0.8
    # critic updates between hard copies of the target critic: every 5 batches of 8 episodes
    # at one update per episode (pymarl: 200 critic steps, also about 5 batches)
    target_update_every: int = 40
    entropy_coef: float = 0.0
    # learn the entropy weight (from entropy_coef up, never below it) so that the actor's own policy's
    # entropy tracks this share of the uniform policy's, log(n_bins); None: entropy_coef stays fixed
    target_entropy_weight: Optional[float] = None
    alpha_lr: float = 0.01  # Adam's learning rate for log(alpha); one step per actor step
    # actor steps per collected batch: more would reuse its on-policy samples unweighted
    actor_updates: int = 1
    # how the critic takes the agent's own bin (models.ComaCritic): "heads" = one output per bin
    # (pymarl's critic); "input" = the bin's heading as an input, one critic evaluated at every bin
    critic_own_action: str = "heads"

    on_policy: ClassVar[bool] = True
    noise_exploration: ClassVar[bool] = False

    def check(self) -> None:
        super().check()
        check(self.n_bins >= 2, "algo.n_bins", self.n_bins, ">= 2")
        check(0.0 <= self.td_lambda <= 1.0, "algo.td_lambda", self.td_lambda, "[0, 1]")
        check(self.target_update_every >= 1, "algo.target_update_every", self.target_update_every, ">= 1")
        check(self.target_entropy_weight is None or 0.0 < self.target_entropy_weight <= 1.0,
              "algo.target_entropy_weight", self.target_entropy_weight, "null or a float in (0, 1]")
        check(self.target_entropy_weight is None or self.entropy_coef > 0.0, "algo.entropy_coef", self.entropy_coef,
              "a float > 0 with algo.target_entropy_weight set (the initial entropy weight)")
        check(self.alpha_lr > 0.0, "algo.alpha_lr", self.alpha_lr, "> 0")
        check(self.actor_updates >= 1, "algo.actor_updates", self.actor_updates, "an int >= 1")
        check(self.critic_own_action in COMA_OWN_ACTIONS, "algo.critic_own_action", self.critic_own_action,
              " | ".join(COMA_OWN_ACTIONS))

    def actor_spec(self, task: TaskSpec) -> ActorSpec:
        return ActorSpec(obs_shape=task.obs_shape, n_agents=task.n_agents, hidden=self.hidden,
                         features=self.actor_features, n_bins=self.n_bins)

    def build(self, task: TaskSpec, exploration: ExplorationConfig) -> Learner:
        actor = build_actor(self.actor_spec(task))
        explore = CategoricalExploration(actor.bins, eps_init=exploration.eps_start, eps_end=exploration.eps_end,
                                         annealing_episodes=exploration.anneal_episodes, logits_key=actor.out_key)
        critic = ComaCritic(task.n_agents, task.obs_dim, task.state_dim, self.n_bins, hidden_size=self.critic_hidden,
                            features=self.critic_input(task), own_action=self.critic_own_action)
        loss = ComaLoss(actor, critic, n_agents=task.n_agents, n_bins=self.n_bins, gamma=self.gamma,
                        td_lambda=self.td_lambda, entropy_coef=self.entropy_coef,
                        target_entropy_weight=self.target_entropy_weight)
        # TorchRL's HardUpdate copies on every (interval + 1)-th step
        updater = HardUpdate(loss, value_network_update_interval=self.target_update_every - 1)
        return Learner.assemble(actor, explore, loss, {"actor": self.actor_lr, "critic": self.critic_lr},
                                self.grad_clip, updater, on_policy=True,
                                updates_per_episode=self.updates_per_episode, actor_updates=self.actor_updates,
                                extra_groups=(None if loss.log_alpha is None
                                              else {"alpha": ([loss.log_alpha], self.alpha_lr)}))
