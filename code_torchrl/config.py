"""Structured configs of the training application.

The dataclasses are Hydra's schema: a YAML file or a command-line override with an
unknown key or a wrong type fails during composition. ``validate`` then checks ranges
and choices, so a bad value stops the run in one line before any work is done.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Mapping

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

ALGORITHMS = ("code", "naive_default", "maddpg", "vdn", "iql", "shapley", "coma")
FEATURES = ("raw", "ego", "ego_approach")  # code_torchrl.models.FEATURES (kept here so configs load without torch)
LOGGERS = ("tensorboard", "csv")  # TorchRL loggers that write to the run folder (the project stays wandb-free)


@dataclass
class EnvConfig:
    """Keyword arguments of ``SwarmAvoidanceEnv`` (the paper's values as defaults)."""

    name: str = "2u1o"
    n_uavs: int = 2
    n_obstacles: int = 1
    arena_width: float = 300.0
    arena_length: float = 300.0
    dt: float = 1.0
    max_steps: int = 60
    uav_speed: float = 10.0
    obstacle_speed: float = 5.0
    sensing_range: float = 100.0
    fov_deg: float = 270.0
    d_obs: float = 10.0
    d_v2v: float = 10.0
    target_radius: float = 15.0
    max_turn_deg: float = 90.0
    reward_direction: str = "target"
    # "terminate": leaving the arena is a failed mission. As a truncation, TD targets
    # bootstrap through the exit as if the mission went on, and policies learn to fly out
    # past their targets (docs/results.md); the environment class keeps "truncate".
    leave_arena: str = "terminate"
    # the objective (docs/environment.md, "Rewards"); the class defaults are the paper's
    timeout: str = "truncate"
    absorbing_success: bool = False
    r_energy: float = 0.0
    observe_time: bool = False
    r_collide: float = -10.0
    r_target: float = 10.0
    # team reward on the step a UAV leaves the arena; 0 as in the paper (see docs/results.md,
    # "Beyond the paper", for what it changes on 5U3O and 8U4O)
    r_exit: float = 0.0
    formation_spacing: float = 30.0
    n_waypoints: int = 3
    path_jitter: float = 20.0
    meet_time: list[float] = field(default_factory=lambda: [8.0, 16.0])
    approach_cone_deg: float = 60.0
    aim_jitter: float = 4.0


@dataclass
class AlgoConfig:
    """One schema for every algorithm; each ``conf/algo/*.yaml`` sets what it uses."""

    name: str = "code"
    # CoDe / Naive Default
    baseline: str = "counterfactual"
    # "dpg" learns far better here (docs/results.md); it makes the baseline a diagnostic only
    actor_update: str = "dpg"
    num_samples: int = 10
    sigma: float = 0.2
    normalize_advantage: bool = True  # stochastic actor update only (with dpg it would only rescale)
    # TD3's stabilisers for the centralised-critic learners (code, naive_default, maddpg);
    # the paper has none of them (conf/experiment/*.yaml of its reproduction switch them off)
    target_actor: bool = True
    twin_critic: bool = True
    target_noise: float = 0.2
    target_noise_clip: float = 0.5
    lambda_return: float = 0.0  # critic targets: 0 = one-step TD (the paper), else lambda-returns
    greedy_pull: float = 0.0  # dpg: pull the actor toward its best sampled action (CoDeLoss)
    # under dpg the baseline does not enter the gradient: it is computed (and logged) on every
    # k-th update only; the stochastic update computes it on every update
    baseline_every: int = 10
    # shared by all
    gamma: float = 0.99
    tau: float = 0.01
    actor_lr: float = 5e-4
    critic_lr: float = 1e-3
    grad_clip: float = 10.0
    batch_episodes: int = 32
    updates_per_episode: float = 1.0
    buffer_episodes: int = 5000
    action_penalty: float = 0.0
    hidden: int = 32
    # actor input: "raw" = the flattened world-frame observation (the paper's array);
    # "ego" = the same vectors in the UAV's heading frame plus the way to its target
    actor_features: str = "ego"
    critic_features: str = "ego"  # the same choice for each agent's part of the critic's joint observation
    critic_hidden: int = 256
    critic_depth: int = 1  # ReLU layers after the branches of the centralised critic (the paper: 1)
    critic_branch: int = 32  # width of each input branch of the centralised critic (the paper: 32)
    # Shapley Q
    num_permutations: int = 5
    exact_shapley: bool = False
    # COMA (on-policy)
    n_bins: int = 11
    td_lambda: float = 0.8
    target_update_every: int = 200
    entropy_coef: float = 0.0


@dataclass
class ExplorationConfig:
    """a = π(o)(1-ε) + N(0, noise_std)·ε, ε annealed exponentially per collected episode."""

    eps_start: float = 1.0
    eps_end: float = 0.1
    anneal_episodes: int = 2000  # the paper anneals over 12000 episodes of a much longer run
    noise_std: float = 0.5


@dataclass
class TrainConfig:
    episodes: int = 3000  # CoDe reaches 95 % success on 2U1O within it (docs/results.md)
    num_envs: int = 16
    warmup_episodes: int = 64
    eval_every: int = 500
    eval_episodes: int = 100
    eval_seed: int = 1_000_003  # held-back test episodes, used once at the end
    validation_seed: int = 2_000_003  # periodic evaluation and the choice of the best actor
    checkpoint_every: int = 500
    resume: bool = False
    overwrite: bool = False
    progress: bool = True
    threads: int = 1
    collector_workers: int = 0  # 0: collect in this process; k: k TorchRL worker processes
    # False: delete buffer.pt once the run has finished (hundreds of MB to GBs a run). Only
    # extending a finished run needs it; the sweeps (conf/experiment) set False.
    keep_buffer: bool = True
    time_budget_s: float = 0.0
    # metres added to env.d_obs and env.d_v2v in the training episodes only: validation and
    # test keep the task's distances (docs/results.md, "A safety margin in training")
    safety_margin: float = 0.0


@dataclass
class Config:
    env: EnvConfig = field(default_factory=EnvConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    reward: str = "ave"
    seed: int = 0
    device: str = "cpu"
    logger: str = "tensorboard"  # TorchRL's get_logger: tensorboard | csv
    run_dir: str = "."


#: What a run saved before an option existed was trained with, where the option's default differs.
PRE_OPTION_VALUES: dict[str, dict[str, Any]] = {
    "algo": {"target_actor": False, "twin_critic": False, "target_noise": 0.0, "baseline_every": 1},
}


def _pre_option_defaults() -> Any:
    """The schema with the values a run saved before a changed default was trained with."""
    return OmegaConf.merge(OmegaConf.structured(Config), PRE_OPTION_VALUES)


def saved_config(saved: dict[str, Any]) -> Any:
    """A run's saved config on the schema: keys it lacks get the values it was trained with."""
    return OmegaConf.merge(_pre_option_defaults(), saved)


# Keys that set how long a run goes on or how it is run, not what it learns: a run folder
# may be continued or skipped under another value of these, and they stay out of the
# configuration hash that names multirun folders.
BUDGET_KEYS = (
    "train.episodes", "train.time_budget_s", "train.resume", "train.overwrite", "train.progress",
    "train.keep_buffer", "train.checkpoint_every", "run_dir",
)


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, Mapping):
        flat: dict[str, Any] = {}
        for key, value in node.items():
            flat.update(_flatten(value, f"{prefix}{key}."))
        return flat
    return {prefix[:-1]: node}


def comparable(cfg: Any) -> dict[str, Any]:
    """The flat resolved config (``"algo.actor_lr": 0.0005``) without Hydra's node and the budget keys.

    Two runs with equal ``comparable`` configs learn the same thing; accepts a DictConfig
    (Hydra's, with or without its ``hydra`` node) or the plain dict a checkpoint stores.
    """
    if isinstance(cfg, DictConfig):
        plain = OmegaConf.to_container(cfg, resolve=False)
        plain.pop("hydra", None)
        plain.pop("run_dir", None)  # ${hydra:runtime.output_dir}: not resolvable while Hydra names the folder
        cfg = OmegaConf.to_container(OmegaConf.create(plain), resolve=True)
    flat = _flatten(cfg)
    return {key: value for key, value in flat.items() if key not in BUDGET_KEYS and not key.startswith("hydra.")}


def comparable_saved(saved: Any) -> dict[str, Any]:
    """:func:`comparable` of a saved config, a key it lacks (a run made before the key existed)
    taken at the value the run was trained with (:func:`saved_config`): its schema default,
    or the earlier behaviour where the default has changed since (``PRE_OPTION_VALUES``)."""
    return {**comparable(_pre_option_defaults()), **comparable(saved)}


def config_diff(saved: Any, requested: Any) -> list[str]:
    """``key: saved -> requested`` for every non-budget key that differs, sorted by key."""
    a, b = comparable_saved(saved), comparable(requested)
    missing = "(absent)"
    return [f"{key}: {a.get(key, missing)!r} -> {b.get(key, missing)!r}"
            for key in sorted(set(a) | set(b)) if a.get(key, missing) != b.get(key, missing)]


def config_hash(cfg: Any) -> str:
    """Eight hex digits naming ``comparable(cfg)``: the same for the same run, whatever the budget."""
    text = json.dumps(comparable(cfg), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def _config_hash_resolver(*, _root_: DictConfig) -> str:
    return config_hash(_root_)


def register_configs() -> None:
    """Register the schema so ``conf/config.yaml`` can extend it (``defaults: [schema]``), and
    the ``${code_config_hash:}`` resolver that makes multirun folders unique per config."""
    cs = ConfigStore.instance()
    cs.store(name="schema", node=Config)
    if not OmegaConf.has_resolver("code_config_hash"):
        OmegaConf.register_new_resolver("code_config_hash", _config_hash_resolver)


class ConfigError(ValueError):
    """A configuration value outside what is allowed (reported in one line)."""


def _check(ok: bool, key: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"{key}={value!r} is invalid; allowed: {allowed}")


def check_device(device: str, key: str = "device") -> None:
    """``device`` must name a device this torch build can use (a CPU-only torch has no ``cuda``)."""
    import torch

    _check(device == "cpu" or device.startswith("cuda"), key, device, "cpu | cuda | cuda:N")
    if device.startswith("cuda"):
        index = device.partition(":")[2]
        _check(index == "" or index.isdigit(), key, device, "cpu | cuda | cuda:N")
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        _check(count > 0, key, device, "cpu (torch.cuda.is_available() is False: this torch build or machine has no GPU)")
        _check(index == "" or int(index) < count, key, device, f"cpu | cuda | cuda:0 ... cuda:{count - 1}")


def validate(cfg: Any) -> None:
    """Check choices and ranges that types alone cannot express.

    Environment values (the reward mode ``reward`` too) are checked by ``SwarmAvoidanceEnv``
    itself when the app builds it, still before any work; they are not repeated here.
    """
    _check(cfg.algo.name in ALGORITHMS, "algo.name", cfg.algo.name, " | ".join(ALGORITHMS))
    _check(cfg.algo.baseline in ("counterfactual", "default_action"), "algo.baseline", cfg.algo.baseline, "counterfactual | default_action")
    for key in ("actor_features", "critic_features"):
        _check(getattr(cfg.algo, key) in FEATURES, f"algo.{key}", getattr(cfg.algo, key), " | ".join(FEATURES))
    _check(cfg.algo.actor_update in ("dpg", "stochastic"), "algo.actor_update", cfg.algo.actor_update, "dpg | stochastic")
    check_device(cfg.device)
    _check(cfg.logger in LOGGERS, "logger", cfg.logger, " | ".join(LOGGERS))
    positive = {
        "algo.num_samples": cfg.algo.num_samples, "algo.batch_episodes": cfg.algo.batch_episodes,
        "algo.buffer_episodes": cfg.algo.buffer_episodes, "algo.actor_lr": cfg.algo.actor_lr,
        "algo.critic_lr": cfg.algo.critic_lr, "algo.grad_clip": cfg.algo.grad_clip, "algo.sigma": cfg.algo.sigma,
        "algo.num_permutations": cfg.algo.num_permutations, "algo.n_bins": cfg.algo.n_bins - 1,
        "train.episodes": cfg.train.episodes, "train.num_envs": cfg.train.num_envs,
        "train.eval_every": cfg.train.eval_every, "train.eval_episodes": cfg.train.eval_episodes,
        "train.checkpoint_every": cfg.train.checkpoint_every, "train.threads": cfg.train.threads,
        "exploration.anneal_episodes": cfg.exploration.anneal_episodes,
    }
    for key, value in positive.items():
        _check(value > 0, key, value if key != "algo.n_bins" else cfg.algo.n_bins, "> 0" if key != "algo.n_bins" else ">= 2")
    _check(0.0 <= cfg.algo.gamma < 1.0, "algo.gamma", cfg.algo.gamma, "[0, 1)")
    _check(0.0 < cfg.algo.tau <= 1.0, "algo.tau", cfg.algo.tau, "(0, 1]")
    _check(0.0 <= cfg.algo.td_lambda <= 1.0, "algo.td_lambda", cfg.algo.td_lambda, "[0, 1]")
    _check(cfg.algo.updates_per_episode >= 0, "algo.updates_per_episode", cfg.algo.updates_per_episode, ">= 0")
    _check(0.0 <= cfg.exploration.eps_end <= cfg.exploration.eps_start <= 1.0, "exploration.eps_start/eps_end",
           (cfg.exploration.eps_start, cfg.exploration.eps_end), "0 <= eps_end <= eps_start <= 1")
    _check(cfg.exploration.noise_std >= 0, "exploration.noise_std", cfg.exploration.noise_std, ">= 0")
    _check(cfg.train.collector_workers >= 0 and (cfg.train.collector_workers == 0 or cfg.train.num_envs % cfg.train.collector_workers == 0),
           "train.collector_workers", cfg.train.collector_workers, ">= 0 and dividing train.num_envs")
    _check(cfg.algo.baseline_every >= 1, "algo.baseline_every", cfg.algo.baseline_every, ">= 1")
    _check(0.0 <= cfg.algo.lambda_return <= 1.0, "algo.lambda_return", cfg.algo.lambda_return, "[0, 1]")
    _check(cfg.train.safety_margin >= 0.0, "train.safety_margin", cfg.train.safety_margin, "a float >= 0 (metres)")
    _check(cfg.algo.critic_depth >= 1, "algo.critic_depth", cfg.algo.critic_depth, "an int >= 1")
    _check(cfg.algo.greedy_pull >= 0.0, "algo.greedy_pull", cfg.algo.greedy_pull, "a float >= 0")
    _check(not cfg.algo.greedy_pull or cfg.algo.actor_update == "dpg", "algo.greedy_pull", cfg.algo.greedy_pull,
           "0 unless algo.actor_update=dpg")
    _check(cfg.algo.target_noise >= 0, "algo.target_noise", cfg.algo.target_noise, ">= 0 (0 = no smoothing)")
    _check(cfg.algo.target_noise_clip > 0, "algo.target_noise_clip", cfg.algo.target_noise_clip, "> 0")
    _check(cfg.train.warmup_episodes >= 0, "train.warmup_episodes", cfg.train.warmup_episodes, ">= 0")
    _check(cfg.train.time_budget_s >= 0, "train.time_budget_s", cfg.train.time_budget_s, ">= 0 (0 = no limit)")
    _check(not (cfg.train.resume and cfg.train.overwrite), "train.resume/overwrite", (True, True), "at most one of them true")
