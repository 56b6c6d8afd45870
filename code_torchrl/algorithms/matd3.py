"""MATD3 (``algo=matd3``): MADDPG with all of TD3's stabilisers, the delayed policy update included.

Ackermann et al. (2019), "Reducing Overestimation Bias in Multi-Agent Domains Using Double
Centralized Critics": twin centralised critics with the minimum in the target, target-policy
smoothing and the actor (with the target networks) updated on every second critic step. The
default learner already gives MADDPG the first two (conf/learner/td3.yaml); this algorithm adds
the delay and keeps all three under ``learner=paper``, which has nothing to switch off here.
"""
from __future__ import annotations

from dataclasses import dataclass

from .base import register_algorithm
from .maddpg import MADDPGConfig

__all__ = ["MATD3Config"]


@register_algorithm
@dataclass
class MATD3Config(MADDPGConfig):
    """:class:`MADDPGConfig` with ``policy_delay = 2`` (TD3's d); the same loss, critics and actor."""

    name: str = "matd3"
    policy_delay: int = 2
