"""MAPPO (``algo=mappo``) and IPPO (``algo=ippo``): PPO with the shared recurrent actor, trained on-policy.

Both train the same actor as every other algorithm (the GRU on ``algo.actor_features``, one
set of parameters for all UAVs), acting through a Gaussian with a learned log-std
(:class:`~code_torchrl.models.GaussianSampler`), with TorchRL's clipped PPO objective and GAE
(:class:`~code_torchrl.losses.EpisodePPOLoss`). They differ in the value only: MAPPO's is
centralised, ``V(s, o_1..o_n)`` of the team (Yu et al. 2022); IPPO's is each UAV's own
``V(o_i)`` (de Witt et al. 2020).
"""
from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule

from code_torchrl.errors import check
from code_torchrl.losses import EpisodePPOLoss
from code_torchrl.models import AgentValueCritic, GaussianSampler, StateValueCritic, build_actor

from .base import AlgoConfig, ExplorationConfig, TaskSpec, register_algorithm
from .learner import Learner

__all__ = ["IPPOConfig", "MAPPOConfig", "PPOConfig", "PPOLearner"]

VALUE_KEY = ("agents", "state_value")


@dataclass
class PPOLearner(Learner):
    """PPO's passes over each fresh batch: minibatches of whole episodes, ``epochs`` passes.

    A batch of ``k`` episodes gets ``ceil(k * updates_per_episode)`` gradient steps, as many as
    the other learners take for ``k`` episodes (each steps actor and critic); they are
    ``epochs`` passes over the batch, each over ``ceil(steps / epochs)`` minibatches (at most
    ``k``) of whole episodes in a fresh random order, the last pass cut short where the steps
    do not divide evenly. Advantages and value targets are computed once, before the first step.
    """

    epochs: int = 4

    def update_on_policy(self, batch: TensorDictBase) -> tuple[dict[str, float], dict[str, int]]:
        k = batch.shape[0]
        steps = math.ceil(round(k * self.updates_per_episode, 9))
        if not steps:
            return {}, {"actor": 0, "critic": 0}
        prepared, stats = self.loss.prepare(batch)
        chunks = min(k, math.ceil(steps / self.epochs))
        info: dict[str, float] = {}
        taken = 0
        while taken < steps:
            for rows in torch.randperm(k).tensor_split(chunks):
                info = self.update(prepared[rows.to(prepared.device)])
                taken += 1
                if taken == steps:
                    break
        return {**info, **stats}, {"actor": steps, "critic": steps}


@dataclass
class PPOConfig(AlgoConfig):
    """The settings MAPPO and IPPO share; a subclass says which value it learns (:meth:`value_module`).

    Defaults are the published ones: clip 0.2 and GAE lambda 0.95 (Schulman et al. 2017,
    Yu et al. 2022), entropy coefficient 0.01 (MAPPO), value coefficient 0.5 (PPO's and
    Stable-Baselines3's), advantages standardised over each batch (MAPPO). With actor and
    critic in separate Adam optimisers the value coefficient scales the critic's gradient
    only, against ``grad_clip``. ``epochs``: passes over each fresh batch (see
    :class:`PPOLearner`); 4 as in PPO's Atari setting, which at one step per episode makes
    minibatches of 4 episodes. ``init_std``: the Gaussian's spread before training, in units
    of the action range [-1, 1] (the others' ``exploration.noise_std``).
    """

    clip_epsilon: float = 0.2
    gae_lambda: float = 0.95
    epochs: int = 4
    entropy_coef: float = 0.01
    value_coef: float = 0.5
    normalize_advantage: bool = True
    init_std: float = 0.5

    on_policy: ClassVar[bool] = True
    noise_exploration: ClassVar[bool] = False

    def check(self) -> None:
        super().check()
        check(0.0 < self.clip_epsilon < 1.0, "algo.clip_epsilon", self.clip_epsilon, "(0, 1)")
        check(0.0 <= self.gae_lambda <= 1.0, "algo.gae_lambda", self.gae_lambda, "[0, 1]")
        check(self.epochs >= 1, "algo.epochs", self.epochs, "an int >= 1")
        check(self.entropy_coef >= 0.0, "algo.entropy_coef", self.entropy_coef, ">= 0")
        check(self.value_coef > 0.0, "algo.value_coef", self.value_coef, "> 0")
        check(self.init_std > 0.0, "algo.init_std", self.init_std, "> 0")

    @abstractmethod
    def value_module(self, task: TaskSpec) -> TensorDictModule:
        """The critic: a ``TensorDictModule`` writing ``("agents", "state_value")`` ``[*, n, 1]``."""

    def build(self, task: TaskSpec, exploration: ExplorationConfig) -> Learner:
        # exploration.* does not apply: the policy's own Gaussian explores, its spread learned
        actor = build_actor(self.actor_spec(task))
        sampler = GaussianSampler(init_std=self.init_std, loc_key=actor.out_key)
        loss = EpisodePPOLoss(actor, self.value_module(task), sampler, n_agents=task.n_agents, gamma=self.gamma,
                              lmbda=self.gae_lambda, clip_epsilon=self.clip_epsilon, entropy_coef=self.entropy_coef,
                              value_coef=self.value_coef, normalize_advantage=self.normalize_advantage)
        return PPOLearner.assemble(actor, sampler, loss, {"actor": self.actor_lr, "critic": self.critic_lr},
                                   self.grad_clip, None, on_policy=True, updates_per_episode=self.updates_per_episode,
                                   actor_extra=[sampler.log_std], epochs=self.epochs)


@register_algorithm
@dataclass
class MAPPOConfig(PPOConfig):
    """MAPPO: the centralised value of the team on the global state and every UAV's observation."""

    name: str = "mappo"

    def value_module(self, task: TaskSpec) -> TensorDictModule:
        critic = StateValueCritic(task.n_agents, task.obs_shape, task.state_dim, hidden_size=self.critic_hidden,
                                  features=self.critic_input(task))
        return TensorDictModule(critic, in_keys=["state", ("agents", "observation")], out_keys=[VALUE_KEY])


@register_algorithm
@dataclass
class IPPOConfig(PPOConfig):
    """IPPO: each UAV's own value on its own observation (and its id), shared parameters."""

    name: str = "ippo"

    def value_module(self, task: TaskSpec) -> TensorDictModule:
        critic = AgentValueCritic(task.n_agents, task.obs_shape, hidden_size=self.critic_hidden,
                                  features=self.critic_input(task))
        return TensorDictModule(critic, in_keys=[("agents", "observation")], out_keys=[VALUE_KEY])
