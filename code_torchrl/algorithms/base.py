"""The registry of algorithms and what every algorithm's typed config shares.

An algorithm is one config dataclass (a subclass of :class:`AlgoConfig`, decorated with
:func:`register_algorithm`) that builds its :class:`~code_torchrl.algorithms.Learner`; the
decorator stores it in Hydra's ``algo`` group as ``<name>_schema``, which
``conf/algo/<name>.yaml`` extends. A key the algorithm does not have is then rejected
when Hydra composes the config. docs/extending.md walks through adding one.
"""
from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.objectives import LossModule, SoftUpdate

from code_torchrl.errors import ConfigError, check
from code_torchrl.models import (
    FEATURES,
    ActorSpec,
    AnnealedEpsilon,
    EpsilonMixExploration,
    GRUActor,
    build_actor,
    make_features,
)

from .learner import Learner

__all__ = [
    "ALGORITHMS",
    "AlgoConfig",
    "ExplorationConfig",
    "OffPolicyConfig",
    "TaskSpec",
    "algo_config",
    "register_algorithm",
]

#: algorithm name -> its config dataclass (``algo=<name>``)
ALGORITHMS: dict[str, type[AlgoConfig]] = {}


@dataclass
class ExplorationConfig:
    """a = π(o)(1-ε) + N(0, noise_std)·ε, ε annealed exponentially per collected episode."""

    eps_start: float = 1.0
    eps_end: float = 0.1
    anneal_episodes: int = 2000  # the paper anneals over 12000 episodes of a much longer run
    noise_std: float = 0.5
    # < 1: only this share of the UAVs, drawn per episode, explore (models.EpsilonMixExploration)
    agent_fraction: float = 1.0


@dataclass(frozen=True)
class TaskSpec:
    """What the networks need to know of the task: agents, per-agent observation, global state."""

    n_agents: int
    obs_shape: tuple[int, ...]
    state_dim: int
    n_obstacles: int = 0
    rules: Any = None  # the env's TaskRules, for critics that compute with the task's physics


    @property
    def obs_dim(self) -> int:
        return math.prod(self.obs_shape)

    @classmethod
    def of(cls, env: EnvBase) -> TaskSpec:
        """The task of a swarm environment (bare or under transforms)."""
        base = env.base_env if isinstance(env, TransformedEnv) else env
        obs_shape = tuple(env.observation_spec["agents", "observation"].shape[2:])
        return cls(n_agents=base.n_uavs, obs_shape=obs_shape, state_dim=base.state_dim,
                   n_obstacles=base.n_obstacles, rules=base.rules)


#: the default of ``algo.actor_features`` and ``algo.critic_features``: whatever ``algo.features`` is
FOLLOW_FEATURES = "${.features}"


@dataclass
class AlgoConfig(ABC):
    """Settings every algorithm has (``algo.*``); a subclass adds its own and builds its learner.

    The inputs and the optimiser settings live here, once, so that every algorithm is compared
    on the same terms: the same per-agent feature map for its actor and every critic
    (``features``), the same learning rates, gradient clip and gradient steps per collected
    episode. An algorithm's YAML sets only what is its own; ``tuning=legacy``
    (conf/tuning_keys/) restores the per-algorithm values of the earlier comparison.
    """

    name: str = ""
    gamma: float = 0.99
    actor_lr: float = 5e-4
    critic_lr: float = 1e-3
    grad_clip: float = 10.0
    hidden: int = 32
    # what every actor and critic reads of each agent's observation (code_torchrl.models.FEATURES):
    # "raw" = the flattened world-frame observation (the paper's array); "ego" = the same vectors
    # in the UAV's heading frame plus the way to its target; "ego_approach" = ego plus each
    # sensed object's closest approach
    features: str = "ego"
    # the actor's and the critics' input on their own; both follow algo.features unless set
    actor_features: str = FOLLOW_FEATURES
    critic_features: str = FOLLOW_FEATURES
    critic_hidden: int = 256
    # gradient steps per collected episode: off-policy learners draw a replayed batch for each,
    # on-policy ones (COMA) take them as critic passes over the fresh batch
    updates_per_episode: float = 1.0

    #: whether the learner updates on each collected batch right away (no replay buffer)
    on_policy: ClassVar[bool] = False
    #: whether the learner explores by the epsilon-mix noise of ``exploration.*`` (COMA and PPO
    #: explore by their own policies, so the noise options do not apply to them)
    noise_exploration: ClassVar[bool] = True
    #: shared settings (``actor_lr``, ``critic_lr``, ``grad_clip``, ``updates_per_episode``,
    #: ``features``) this algorithm sets otherwise by default, each with the reason (tests/test_fairness.py)
    tuning_exceptions: ClassVar[dict[str, str]] = {}

    def __post_init__(self) -> None:
        # Hydra resolves the interpolation; a config built in Python resolves it here
        for key in ("actor_features", "critic_features"):
            if getattr(self, key) == FOLLOW_FEATURES:
                setattr(self, key, self.features)

    def check(self) -> None:
        """One-line :class:`~code_torchrl.errors.ConfigError` for a value out of range."""
        features = " | ".join(FEATURES)
        for key in ("features", "actor_features", "critic_features"):
            check(getattr(self, key) in FEATURES, f"algo.{key}", getattr(self, key), features)
        for key in ("actor_lr", "critic_lr", "grad_clip"):
            check(getattr(self, key) > 0, f"algo.{key}", getattr(self, key), "> 0")
        check(0.0 <= self.gamma < 1.0, "algo.gamma", self.gamma, "[0, 1)")
        check(self.updates_per_episode >= 0, "algo.updates_per_episode", self.updates_per_episode, ">= 0")

    def critic_input(self, task: TaskSpec) -> nn.Module | None:
        """The map every critic applies to each agent's observation first (``algo.critic_features``):
        pass it as ``features=`` to the critic, so that the critics see what the actor sees."""
        return make_features(self.critic_features, task.obs_shape)

    def actor_spec(self, task: TaskSpec) -> ActorSpec:
        """The actor this algorithm trains (saved in checkpoints to rebuild it alone)."""
        return ActorSpec(obs_shape=task.obs_shape, n_agents=task.n_agents, hidden=self.hidden,
                         features=self.actor_features)

    def actor_and_exploration(self, task: TaskSpec, exploration: ExplorationConfig) -> tuple[GRUActor, AnnealedEpsilon]:
        """The actor and the paper's epsilon-mix exploration around it."""
        actor = build_actor(self.actor_spec(task))
        return actor, EpsilonMixExploration(
            eps_init=exploration.eps_start,
            eps_end=exploration.eps_end,
            annealing_episodes=exploration.anneal_episodes,
            noise_std=exploration.noise_std,
            agent_fraction=exploration.agent_fraction,
        )

    @abstractmethod
    def build(self, task: TaskSpec, exploration: ExplorationConfig) -> Learner:
        """The untrained learner of this algorithm on ``task``."""


@dataclass
class OffPolicyConfig(AlgoConfig):
    """Settings of the learners trained on replayed episodes, with soft target updates."""

    tau: float = 0.01
    batch_episodes: int = 32
    buffer_episodes: int = 5000
    # > 0: the buffer holds the most recent whole episodes up to this many steps, unpadded
    # (code_torchrl.buffer.StepReplayBuffer), instead of buffer_episodes rows padded to the horizon
    buffer_steps: int = 0
    action_penalty: float = 0.0
    # TD3's delayed policy update: the actor and the target networks step on every k-th critic step
    policy_delay: int = 1

    def check(self) -> None:
        super().check()
        check(0.0 < self.tau <= 1.0, "algo.tau", self.tau, "(0, 1]")
        check(isinstance(self.policy_delay, int) and self.policy_delay >= 1, "algo.policy_delay", self.policy_delay,
              "an int >= 1")
        for key in ("batch_episodes", "buffer_episodes"):
            check(getattr(self, key) > 0, f"algo.{key}", getattr(self, key), "> 0")
        check(self.buffer_steps >= 0, "algo.buffer_steps", self.buffer_steps, ">= 0 (0 = size in episodes)")

    def learner(self, actor: GRUActor, exploration: AnnealedEpsilon, loss: LossModule) -> Learner:
        """Adam on actor and critic, ``SoftUpdate(tau)`` of the target networks with each actor step."""
        return Learner.assemble(actor, exploration, loss, {"actor": self.actor_lr, "critic": self.critic_lr},
                                self.grad_clip, SoftUpdate(loss, tau=self.tau), policy_delay=self.policy_delay)


AlgoT = TypeVar("AlgoT", bound=type[AlgoConfig])


def register_algorithm(cls: AlgoT) -> AlgoT:
    """Class decorator: ``algo=<cls.name>`` trains with ``cls`` (its Hydra schema is ``algo/<name>_schema``)."""
    name = cls.__dataclass_fields__["name"].default
    if not name:
        raise ValueError(f"{cls.__qualname__} has no name: give its dataclass a `name: str = \"...\"` field")
    known = ALGORITHMS.get(name)
    if known is not None and known.__qualname__ != cls.__qualname__:
        raise ValueError(f"algorithm {name!r} is already registered by {known.__module__}.{known.__qualname__}")
    ALGORITHMS[name] = cls
    ConfigStore.instance().store(group="algo", name=f"{name}_schema", node=cls)
    return cls


def algo_config(node: DictConfig | dict[str, Any]) -> AlgoConfig:
    """The typed config of a composed or saved ``algo`` node; keys its algorithm lacks are refused."""
    name = node.get("name")
    cls = ALGORITHMS.get(name)
    if cls is None:
        raise ConfigError(f"algo.name={name!r} is invalid; allowed: {' | '.join(sorted(ALGORITHMS))}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(node) - fields)
    if unknown:
        raise ConfigError(f"algo.{unknown[0]} is not an option of algo={name}; "
                          f"its options: {', '.join(sorted(fields))}")
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), node))
