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
from code_torchrl.errors import ConfigError
from code_torchrl.models import ActorSpec, GRUActor, build_actor, upgrade_central_critic_keys

__all__ = ["actor_spec", "actor_weights", "load_actor", "load_learner", "load_networks"]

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


#: the loss's state entries that are networks (TorchRL's functional copies and their targets);
#: the rest are counters and schedules that belong to the run, not to what it learned
_NETWORK_PREFIXES = ("actor_network_params.", "target_actor_network_params.", "value_network_params.",
                     "target_value_network_params.")


def load_networks(learner: Learner, checkpoint_path: str | os.PathLike, algo: str,
                  config_key: str = "train.init_from") -> None:
    """Start ``learner`` (of algorithm ``algo``) from a checkpoint's networks as its run ended: the
    actor, the critics and their targets, not its optimisers, counters or replay buffer (a
    curriculum stage, a fine-tuning).

    Set encoders (``algo.actor_encoder=set``, ``algo.critic_encoder=set``) carry over to another
    swarm size; a flat network fixes its size, and a mismatch is a one-line ``ConfigError``.
    """
    path = os.fspath(checkpoint_path)
    if not os.path.isfile(path):
        raise ConfigError(f"{config_key}={path!r} is invalid; allowed: a code-train checkpoint file (checkpoint.pt)")
    state = load_checkpoint(path, map_location="cpu")
    saved_cfg = saved_config(state["config"])
    if saved_cfg.algo.name != algo:
        raise ConfigError(f"{config_key}={path!r} is invalid here: its networks are algo={saved_cfg.algo.name}'s, "
                          f"this run trains algo={algo}")
    own = learner.loss.state_dict()
    saved = {k: v for k, v in upgrade_central_critic_keys(state["learner"]["loss"]).items()
             if k.startswith(_NETWORK_PREFIXES)}
    wanted = {k for k in own if k.startswith(_NETWORK_PREFIXES)}
    if set(saved) != wanted or any(own[k].shape != saved[k].shape for k in wanted):
        encoders = ", ".join(f"algo.{key}={saved_cfg.algo.get(key, 'flat')}"
                             for key in ("actor_encoder", "critic_encoder"))
        raise ConfigError(f"{config_key}={path!r} is invalid here: its networks ({encoders}, "
                          f"{saved_cfg.env.n_uavs}U{saved_cfg.env.n_obstacles}O) do not fit this run's; flat encoders "
                          "fix the swarm size, algo.actor_encoder=set and algo.critic_encoder=set carry over")
    learner.loss.load_state_dict({**own, **saved})
