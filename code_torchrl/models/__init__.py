"""Networks of CoDe and the compared algorithms, by role.

* :mod:`.actors` - the shared recurrent actor (continuous, or over heading bins for COMA)
  and :class:`ActorSpec`, what a checkpoint saves to rebuild it;
* :mod:`.exploration` - the paper's epsilon mix, COMA's categorical sampler, PPO's Gaussian
  sampler, policies;
* :mod:`.critics` - the paper's branch layout (:class:`BranchCritic`) and the critics
  built on it, twin critics (:class:`CriticEnsemble`);
* :mod:`.shield` - the one-step safety shield that may follow the actor;
* :mod:`.features` - ego-frame observation features shared by actors and critics, and the
  step margins a centralised critic may see;
* :mod:`.set_encoder` - the actor input that reads the sensed objects as a set, whatever
  the swarm's size (``algo.actor_encoder=set``);
* :mod:`.set_critic` - the centralised critic that reads the agents as a set, whatever the
  swarm's size (``algo.critic_encoder=set``).

Nothing here depends on the objectives in ``code_torchrl.losses``.
"""

from .actors import ACTOR_ENCODERS, ActorSpec, CategoricalGRUActor, GRUActor, GRUActorNet, build_actor, heading_bins
from .critics import (
    COMA_OWN_ACTIONS,
    AgentCritic,
    AgentValueCritic,
    BranchCritic,
    CentralCritic,
    ComaCritic,
    CriticEnsemble,
    ShapleyCritic,
    StateValueCritic,
    agent_one_hot,
    per_agent_features,
    upgrade_central_critic_keys,
)
from .exploration import (
    AnnealedEpsilon,
    CategoricalExploration,
    EpsilonMixExploration,
    GaussianSampler,
    epsilon_mixed_probs,
    make_policy,
)
from .features import FEATURES, ClosestApproachFeatures, EgoFrameFeatures, StepMarginFeatures, make_features
from .set_critic import CRITIC_ENCODERS, SetCritic
from .set_encoder import SetEncoder
from .shield import SHIELD_KEYS, OneStepShield

__all__ = [
    "ACTOR_ENCODERS",
    "ActorSpec",
    "AgentCritic",
    "AgentValueCritic",
    "AnnealedEpsilon",
    "BranchCritic",
    "COMA_OWN_ACTIONS",
    "CRITIC_ENCODERS",
    "ClosestApproachFeatures",
    "CategoricalExploration",
    "CategoricalGRUActor",
    "CentralCritic",
    "ComaCritic",
    "CriticEnsemble",
    "EgoFrameFeatures",
    "EpsilonMixExploration",
    "FEATURES",
    "GaussianSampler",
    "GRUActor",
    "GRUActorNet",
    "OneStepShield",
    "SHIELD_KEYS",
    "SetCritic",
    "SetEncoder",
    "ShapleyCritic",
    "StateValueCritic",
    "StepMarginFeatures",
    "agent_one_hot",
    "build_actor",
    "epsilon_mixed_probs",
    "heading_bins",
    "make_features",
    "make_policy",
    "per_agent_features",
    "upgrade_central_critic_keys",
]
