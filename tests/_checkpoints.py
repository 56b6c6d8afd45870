"""Untrained code-train checkpoints written without training (for evaluation and export tests), and the
digest of a state dict that pins a default's parameters across code changes."""
from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from pathlib import Path

import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from code_torchrl.algorithms import ExplorationConfig, TaskSpec, algo_config
from code_torchrl.checkpoint import save_checkpoint
from code_torchrl.config import register_configs
from code_torchrl.environment import make_env


def write_untrained_checkpoint(path: Path, env: str = "3u2o", seed: int = 0, overrides: Sequence[str] = ()) -> Path:
    """A checkpoint in code-train's format (config, learner state, actor spec) of an untrained learner;
    ``overrides``: more Hydra overrides of its run config (e.g. ``["algo=vdn"]``, ``["algo.actor_encoder=set"]``)."""
    register_configs()  # the schema that conf/config.yaml composes onto
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfg = compose("config", overrides=[f"env={env}", f"run_dir={path.parent}", f"seed={seed}", *overrides])
    torch.manual_seed(seed)
    algo, task = algo_config(cfg.algo), TaskSpec.of(make_env(cfg, 1, 0))
    learner = algo.build(task, ExplorationConfig(**cfg.exploration))
    save_checkpoint(path, {"format": 3, "config": OmegaConf.to_container(cfg, resolve=True),
                           "learner": learner.state_dict(),
                           "actor_spec": dataclasses.asdict(algo.actor_spec(task))})
    return path


def state_digest(state: dict) -> str:
    """Sixteen hex digits of a state dict's tensor names and bytes, in order: equal iff drawn equally."""
    h = hashlib.sha256()
    for key, value in state.items():
        if isinstance(value, torch.Tensor):
            h.update(key.encode())
            h.update(value.detach().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]
