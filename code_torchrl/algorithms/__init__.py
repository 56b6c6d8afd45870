"""The algorithms ``code-train`` runs: one module each, one typed config per algorithm, one registry.

Each module of this package defines an algorithm's config dataclass (a subclass of
:class:`AlgoConfig` decorated with :func:`register_algorithm`) whose ``build`` wires its
loss (``code_torchrl.losses``) and networks (``code_torchrl.models``) into a
:class:`Learner`. Every module here is imported below, so a new algorithm needs no
registration line (docs/extending.md, "Adding an algorithm").
"""
from __future__ import annotations

import importlib
import pkgutil
from typing import Any

from torchrl.envs import EnvBase

from .base import ALGORITHMS, AlgoConfig, ExplorationConfig, OffPolicyConfig, TaskSpec, algo_config, register_algorithm
from .learner import Learner

# each module registers its algorithm when imported; importing them all here is the registry's
# single list (a module added to this folder is an algorithm added)
for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")

__all__ = [
    "ALGORITHMS",
    "AlgoConfig",
    "ExplorationConfig",
    "Learner",
    "OffPolicyConfig",
    "TaskSpec",
    "algo_config",
    "build_learner",
    "register_algorithm",
]


def build_learner(cfg: Any, env: EnvBase) -> Learner:
    """The learner of a composed run config (``cfg.algo``, ``cfg.exploration``) on ``env``'s task."""
    exploration = ExplorationConfig(**{key: cfg.exploration[key] for key in ExplorationConfig.__dataclass_fields__})
    return algo_config(cfg.algo).build(TaskSpec.of(env), exploration)
