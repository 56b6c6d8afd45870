"""Conventional planners and trained actors behind one policy interface.

=========  ==============================  ======================================
name       class                           what it does
=========  ==============================  ======================================
e2coop     :class:`E2CoopPolicy`           potential field + arc primitives + PSO
orca       :class:`ORCAPolicy`             ORCA through RVO2 (optional extra)
apf        :class:`APFPolicy`              Khatib artificial potential fields
straight   :class:`StraightPolicy`         fly the pre-planned path, no avoidance
random     :class:`RandomPolicy`           uniform random heading changes
(ckpt)     :class:`ActorPolicy`            a trained GRU actor from a checkpoint
=========  ==============================  ======================================

All are ``TensorDictModuleBase`` modules writing ``("agents", "action")``; planners
read the scene from the environment they are bound to (:meth:`Policy.bind`).
"""
from __future__ import annotations

from typing import Any

from .apf import APFPolicy
from .base import ActorPolicy, Policy, RandomPolicy, ShieldedPolicy, StraightPolicy, base_env
from .e2coop import E2CoopPolicy
from .orca import ORCAPolicy  # imports fine without RVO2; constructing one needs it

PLANNERS = ("e2coop", "orca", "apf", "straight", "random")


def make_planner(name: str, **kwargs: Any) -> Policy:
    """A planner by name (``e2coop | orca | apf | straight | random``) with its keyword arguments."""
    builders = {"e2coop": E2CoopPolicy, "orca": ORCAPolicy, "apf": APFPolicy,
                "straight": StraightPolicy, "random": RandomPolicy}
    try:
        builder = builders[name]
    except KeyError:
        raise ValueError(f"planner {name!r} is not available; allowed: {' | '.join(PLANNERS)}") from None
    return builder(**kwargs)


__all__ = ["Policy", "ActorPolicy", "ShieldedPolicy", "E2CoopPolicy", "ORCAPolicy", "APFPolicy", "StraightPolicy",
           "RandomPolicy", "PLANNERS", "make_planner", "base_env"]
