"""The swarm environment of a run config: what training, evaluation and the planners step.

One place builds it from ``cfg.env`` and ``cfg.reward``, so ``code-train``, ``code-eval``
and the figures run the same scenario under the same transforms.
"""
from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, OmegaConf
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv

from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.models import GRUActor

__all__ = ["base_env", "env_kwargs", "make_env"]


def env_kwargs(cfg: Any) -> dict[str, Any]:
    """``SwarmAvoidanceEnv`` keyword arguments of the scenario ``cfg.env`` (the reward mode is ``cfg.reward``)."""
    kwargs = OmegaConf.to_container(cfg.env, resolve=True) if isinstance(cfg.env, DictConfig) else dict(cfg.env)
    kwargs.pop("name", None)
    kwargs["meet_time"] = tuple(kwargs["meet_time"])
    return kwargs


def make_env(cfg: Any, batch_size: int, seed: int, actor: GRUActor | None = None) -> TransformedEnv:
    """The scenario of ``cfg.env`` with ``cfg.reward`` under an ``InitTracker``; with ``actor``,
    its primer is appended so the env carries the recurrent state (``actor.make_primer()``)."""
    base = SwarmAvoidanceEnv(batch_size=batch_size, reward=cfg.reward, device=cfg.device, seed=seed, **env_kwargs(cfg))
    env = TransformedEnv(base, Compose(InitTracker()))
    if actor is not None:
        env.append_transform(actor.make_primer())
    return env


def base_env(env: EnvBase) -> SwarmAvoidanceEnv:
    """The ``SwarmAvoidanceEnv`` of ``env``, bare or under transforms."""
    return env.base_env if isinstance(env, TransformedEnv) else env
