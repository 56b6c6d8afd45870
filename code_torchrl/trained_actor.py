"""A trained actor from a ``code-train`` checkpoint, rebuilt alone: no env, no critic, no optimiser
(:func:`load_actor`); and the whole learner, for the tools that read its critic (:func:`load_learner`).

Checkpoints since format 3 save the actor's :class:`~code_torchrl.models.ActorSpec`; for
earlier ones it is derived from the run's saved config, so their actors load the same way.
"""
from __future__ import annotations

import os
from typing import Any

import torch

from code_torchrl.algorithms import Learner, TaskSpec, algo_config, build_learner
from code_torchrl.checkpoint import load_checkpoint
from code_torchrl.config import saved_config
from code_torchrl.environment import make_env
from code_torchrl.models import ActorSpec, GRUActor, build_actor

__all__ = ["actor_spec", "actor_weights", "load_actor", "load_learner"]

WHICH = ("best", "last")
_ACTOR_PARAMS = "actor_network_params."  # the loss's functional copy of the actor (TorchRL's convert_to_functional)


def actor_spec(state: dict[str, Any]) -> ActorSpec:
    """The spec of a checkpoint's actor (the saved one, else the one its run config implies)."""
    saved = state.get("actor_spec") or {}
    if "n_agents" in saved:
        return ActorSpec(**saved)
    cfg = saved_config(state["config"])
    # format 2 saved only the observation shape, format 1 nothing: the swarm's observation has
    # one row per UAV and obstacle of 4 features x (x, y) (docs/architecture.md)
    obs_shape = saved.get("obs_shape") or (cfg.env.n_uavs + cfg.env.n_obstacles, 4, 2)
    task = TaskSpec(n_agents=cfg.env.n_uavs, obs_shape=tuple(obs_shape), state_dim=0)  # the actor sees no state
    return algo_config(cfg.algo).actor_spec(task)


def actor_weights(state: dict[str, Any], which: str = "best") -> dict[str, torch.Tensor]:
    """The actor's state dict: the one chosen on the validation seeds (``"best"``, the last one if
    none was chosen) or the final one (``"last"``)."""
    if which not in WHICH:
        raise ValueError(f"which={which!r} is invalid; allowed: {' | '.join(WHICH)}")
    best = (state.get("best") or {}).get("actor")
    if which == "best" and best is not None:
        return best
    loss = state["learner"]["loss"]
    return {key[len(_ACTOR_PARAMS):]: value for key, value in loss.items() if key.startswith(_ACTOR_PARAMS)}


def load_actor(checkpoint_path: str | os.PathLike, device: str = "cpu", which: str = "best",
               swarm: tuple[int, int] | None = None) -> tuple[GRUActor, dict[str, Any]]:
    """The trained actor of a checkpoint (in eval mode) and the run's config as a plain dict.

    ``swarm=(n_uavs, n_obstacles)``: the actor for that swarm (``GRUActor.for_swarm``; a
    ``ValueError`` for a flat actor of another size). Building the actor draws its initial
    weights; the caller's torch RNG is left as it was.
    """
    if which not in WHICH:
        raise ValueError(f"which={which!r} is invalid; allowed: {' | '.join(WHICH)}")
    state = load_checkpoint(checkpoint_path, map_location=device)
    with torch.random.fork_rng(devices=[]):
        actor = build_actor(actor_spec(state))
    actor.load_state_dict(actor_weights(state, which))
    if swarm is not None:
        actor = actor.for_swarm(*swarm)
    return actor.to(device).eval(), state["config"]


def load_learner(checkpoint_path: str | os.PathLike, device: str = "cpu") -> tuple[Learner, Any, dict[str, Any]]:
    """The whole learner of a checkpoint (actor, critic, loss), its config on the schema, and the
    checkpoint's contents. Builds a one-episode env for the task's shapes; :func:`load_actor` is the
    light way to get the actor alone."""
    state = load_checkpoint(checkpoint_path, map_location=device)
    cfg = saved_config(state["config"])  # a checkpoint written before an option existed still loads
    cfg.device = device
    learner = build_learner(cfg, make_env(cfg, 1, 0))
    learner.load_state_dict(state["learner"])
    return learner, cfg, state
