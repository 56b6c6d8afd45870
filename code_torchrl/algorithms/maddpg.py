"""MADDPG: the centralised critic ``f_w(s, o, a)`` and the shared GRU actor (``algo=maddpg``)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from code_torchrl.errors import ConfigError, check
from code_torchrl.losses import MADDPGLoss
from code_torchrl.models import (
    ACTOR_ENCODERS,
    CRITIC_ENCODERS,
    ActorSpec,
    CentralCritic,
    CriticEnsemble,
    SetCritic,
    StepMarginFeatures,
)

from .base import ExplorationConfig, OffPolicyConfig, TaskSpec, register_algorithm
from .learner import Learner

__all__ = ["MADDPGConfig"]


@register_algorithm
@dataclass
class MADDPGConfig(OffPolicyConfig):
    """MADDPG as :class:`~code_torchrl.losses.MADDPGLoss`, with TD3's stabilisers as options.

    ``target_actor``, ``twin_critic`` and ``target_noise`` are TD3's; the paper has none of
    them (``learner=paper`` switches them off, see conf/learner/).
    """

    name: str = "maddpg"
    # "flat": the actor reads the whole observation as one vector (its weights fix n and m);
    # "set": the sensed objects as a set, the same weights for any swarm (models.SetEncoder)
    actor_encoder: str = "flat"
    # "flat": the centralised critic's dense branches on the global state, joint observation and
    # joint action (its weights fix n and m); "set": the agents as a set, the same weights for any
    # swarm (models.SetCritic; critic_branch is its width, critic_hidden and critic_depth its head's)
    critic_encoder: str = "flat"
    critic_branch: int = 32  # width of each input branch of the centralised critic (the paper: 32)
    critic_depth: int = 1  # ReLU layers after the branches of the centralised critic (the paper: 1)
    # the critic also sees each UAV's swept safety margins of the step under the joint action
    # (models.StepMarginFeatures, computed from the global state; the paper's critic does not)
    critic_margins: bool = False
    target_actor: bool = True
    twin_critic: bool = True
    target_noise: float = 0.2
    target_noise_clip: float = 0.5
    lambda_return: float = 0.0  # critic targets: 0 = one-step TD (the paper), else lambda-returns
    # probability that each agent's action is masked out of a critic training row (MADDPGLoss):
    # trains the masked queries of CoDe's counterfactual baseline; 0 = off
    mask_dropout: float = 0.0
    # pull the actor's proposal towards the shield's correction where it changed it (train.shield=true)
    shield_imitation: float = 0.0

    def check(self) -> None:
        super().check()
        check(self.actor_encoder in ACTOR_ENCODERS, "algo.actor_encoder", self.actor_encoder,
              " | ".join(ACTOR_ENCODERS))
        check(self.actor_encoder != "set" or self.actor_features == "ego", "algo.actor_features", self.actor_features,
              "ego with algo.actor_encoder=set (the set encoder puts each row in the heading frame itself)")
        check(self.critic_encoder in CRITIC_ENCODERS, "algo.critic_encoder", self.critic_encoder,
              " | ".join(CRITIC_ENCODERS))
        check(self.critic_encoder != "set" or self.critic_features == "ego", "algo.critic_features",
              self.critic_features, "ego with algo.critic_encoder=set (its set encoder puts each row in the heading "
              "frame itself)")
        check(self.target_noise >= 0, "algo.target_noise", self.target_noise, ">= 0 (0 = no smoothing)")
        check(self.target_noise_clip > 0, "algo.target_noise_clip", self.target_noise_clip, "> 0")
        check(self.critic_depth >= 1, "algo.critic_depth", self.critic_depth, "an int >= 1")
        check(0.0 <= self.lambda_return <= 1.0, "algo.lambda_return", self.lambda_return, "[0, 1]")
        check(0.0 <= self.mask_dropout < 1.0, "algo.mask_dropout", self.mask_dropout, "a float in [0, 1)")
        check(self.shield_imitation >= 0.0, "algo.shield_imitation", self.shield_imitation, "a float >= 0")

    def actor_spec(self, task: TaskSpec) -> ActorSpec:
        return dataclasses.replace(super().actor_spec(task), encoder=self.actor_encoder)

    def critic(self, task: TaskSpec) -> CentralCritic | SetCritic | CriticEnsemble:
        """The joint critic ``f_w(s, o, a)`` (``critic_encoder``), or two of them (``twin_critic``)."""

        if self.critic_margins and (task.rules is None or not task.state_dim):
            raise ConfigError("algo.critic_margins=true needs the swarm env's rules and global state; "
                              f"this task has rules={task.rules!r}, state_dim={task.state_dim}")

        def one() -> CentralCritic | SetCritic:
            margins = StepMarginFeatures(task.rules, task.n_agents, task.n_obstacles) if self.critic_margins else None
            if self.critic_encoder == "set":
                return SetCritic(task.n_agents, task.obs_shape, task.n_obstacles, task.state_dim,
                                 width=self.critic_branch, hidden_size=self.critic_hidden, depth=self.critic_depth,
                                 margins=margins)
            return CentralCritic(task.n_agents, task.obs_dim, task.state_dim, branch_size=self.critic_branch,
                                 hidden_size=self.critic_hidden, depth=self.critic_depth,
                                 features=self.critic_input(task), margins=margins)

        return CriticEnsemble([one(), one()]) if self.twin_critic else one()

    def loss_options(self) -> dict[str, Any]:
        """Keyword arguments of :class:`~code_torchrl.losses.MADDPGLoss` (and CoDe's) from this config."""
        return dict(gamma=self.gamma, action_penalty=self.action_penalty, target_actor=self.target_actor,
                    target_noise=self.target_noise, target_noise_clip=self.target_noise_clip,
                    lambda_return=self.lambda_return, mask_dropout=self.mask_dropout,
                    shield_imitation=self.shield_imitation)

    def build(self, task: TaskSpec, exploration: ExplorationConfig) -> Learner:
        actor, explore = self.actor_and_exploration(task, exploration)
        loss = MADDPGLoss(actor, self.critic(task), n_agents=task.n_agents, **self.loss_options())
        return self.learner(actor, explore, loss)
