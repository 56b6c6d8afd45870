"""Structured configs of the training application.

The dataclasses are Hydra's schema: a YAML file or a command-line override with an
unknown key or a wrong type fails during composition. The ``algo`` node is the chosen
algorithm's own dataclass (``code_torchrl.algorithms``), so it has that algorithm's keys
only. ``validate`` then checks ranges and choices, so a bad value stops the run in one
line before any work is done.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field, fields
from importlib import resources
from typing import Any, Mapping, NamedTuple

import torch
from hydra.core.config_store import ConfigStore
from hydra.errors import ConfigCompositionException
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from code_torchrl.algorithms import ALGORITHMS, AlgoConfig, ExplorationConfig, algo_config
from code_torchrl.errors import ConfigError
from code_torchrl.errors import check as _check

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
    # past their targets (docs/results/ablations.md); the environment class keeps "truncate".
    leave_arena: str = "terminate"
    # the objective (docs/environment.md, "Rewards"); the class defaults are the paper's
    timeout: str = "truncate"
    absorbing_success: bool = False
    r_energy: float = 0.0
    observe_time: bool = False
    r_collide: float = -10.0
    r_target: float = 10.0
    # team reward on the step a UAV leaves the arena; 0 as in the paper (see docs/results/history.md,
    # "Beyond the paper", for what it changes on 5U3O and 8U4O)
    r_exit: float = 0.0
    formation_spacing: float = 30.0
    n_waypoints: int = 3
    path_jitter: float = 20.0
    meet_time: list[float] = field(default_factory=lambda: [8.0, 16.0])
    approach_cone_deg: float = 60.0
    aim_jitter: float = 4.0
    # "native": the compiled step (envs/native.py; CPU, built on first use), "torch": the tensor kernel
    backend: str = "torch"


@dataclass
class TrainConfig:
    episodes: int = 3000  # CoDe reaches 95 % success on 2U1O within it (docs/results/history.md)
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
    # end the run at the first validation whose success rate reaches this (0: never), so that
    # sweeps measuring the wall time to a success level stop paying once it is reached
    stop_at_success: float = 0.0
    # metres added to env.d_obs and env.d_v2v in the training episodes only: validation and
    # test keep the task's distances (docs/results/mission-objective.md, the safety-margin pilot)
    safety_margin: float = 0.0
    # the policies fly through models.OneStepShield (collection, validation and test): each UAV's
    # action is replaced when its next step would come within the safety distance + shield_buffer
    shield: bool = False
    shield_buffer: float = 1.0  # metres
    # turns of each sensed UAV the shield checks (1: it keeps its velocity; k > 1: the worst of k)
    shield_other_turns: int = 1
    # the post-posed shield (code_torchrl.shield_feedback): > 0 replays the actor's proposal as the
    # action taken, the team reward losing this times the share of UAVs whose proposal the shield changed
    shield_penalty: float = 0.0
    # > 0: the chance that the shield flies a training episode falls linearly from 1 to 0 at this
    # episode (validation and test keep it), so the actor meets its own mistakes late in training
    shield_anneal_episodes: int = 0
    # > 0: potential-based shaping of the training episodes' team reward by the swept safety margins
    # (code_torchrl.shield_feedback.MarginShaping, this weight per UAV and kind at the safety distance)
    margin_shaping: float = 0.0
    # a code-train checkpoint whose networks (actor, critics, targets, as its run ended) start this
    # run, with fresh optimisers and an empty replay buffer: a curriculum stage, a fine-tuning
    init_from: str = ""


@dataclass
class Config:
    env: EnvConfig = field(default_factory=EnvConfig)
    algo: Any = MISSING  # the chosen algorithm's dataclass (conf/algo/<name>.yaml extends its <name>_schema)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    reward: str = "ave"
    seed: int = 0
    device: str = "cpu"
    logger: str = "tensorboard"  # TorchRL's get_logger: tensorboard | csv
    run_dir: str = "."


#: What a run saved before an option existed was trained with, where the option's default differs
#: (an ``algo`` entry applies to the algorithms that have the option).
PRE_OPTION_VALUES: dict[str, dict[str, Any]] = {
    "algo": {"target_actor": False, "twin_critic": False, "target_noise": 0.0, "baseline_every": 1},
}
#: The same for one algorithm's runs saved before ``algo.features`` existed (``algo.name`` -> its
#: ``algo`` keys): these critics read the raw array, COMA took one update per batch of 8 episodes.
#: Such a run's own value of these keys is ignored: the flat schema of early runs saved them for
#: every algorithm, including those that did not read them.
PRE_OPTION_VALUES_OF: dict[str, dict[str, Any]] = {
    "vdn": {"critic_features": "raw"},
    "iql": {"critic_features": "raw"},
    "shapley": {"critic_features": "raw"},
    "coma": {"critic_features": "raw", "updates_per_episode": 0.125},
}


class RemovedOption(NamedTuple):
    """An option taken out of the schema, kept here for the runs saved while it existed."""

    neutral: Any  # the value at which it behaved as the code does now
    last_commit: str  # the last commit that had it (git show COMMIT)
    budget: bool = False  # it set how a run was run, not what it learned: any saved value is dropped
    hashed_by: tuple[str, ...] = ()  # the algorithms whose folder hash covered it (at its neutral value)


#: Options that no preset or experiment used, removed after their ablation (docs/runs.md, "Removed
#: options"). A saved run holding one at its neutral value (a budget one at any value) loads, compares
#: and resumes as if it never had it; at another value its actor still loads and evaluates, but the
#: run cannot be continued.
REMOVED_OPTIONS: dict[str, RemovedOption] = {
    "exploration.noise_correlation": RemovedOption(0.0, "060361e"),
    "algo.greedy_pull": RemovedOption(0.0, "060361e", hashed_by=("code", "naive_default")),
    "train.retain_freed_memory": RemovedOption(False, "060361e", budget=True),
}


def removed_options_used(saved: Mapping[str, Any]) -> dict[str, Any]:
    """The removed options (flat keys) a saved config set to a value that today's code cannot train with."""
    flat = _flatten(saved)
    return {key: flat[key] for key, option in REMOVED_OPTIONS.items()
            if key in flat and not option.budget and flat[key] != option.neutral}


def describe_removed(used: Mapping[str, Any]) -> str:
    """``key=value`` of each of ``used`` and the commit that last had it, for one-line errors."""
    by_commit: dict[str, list[str]] = {}
    for key, value in used.items():
        by_commit.setdefault(REMOVED_OPTIONS[key].last_commit, []).append(f"{key}={value}")
    return "; ".join(f"{' and '.join(items)} ({'options' if len(items) > 1 else 'an option'} removed after commit "
                     f"{commit})" for commit, items in by_commit.items())


def _without_removed(values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` less every removed option, whatever its value: the schema no longer has the key."""
    out = dict(values)
    for key in REMOVED_OPTIONS:
        node, _, leaf = key.partition(".")
        if isinstance(out.get(node), Mapping) and leaf in out[node]:
            out[node] = {name: value for name, value in out[node].items() if name != leaf}
    return out


def _saved_algorithm(saved: Mapping[str, Any]) -> type[AlgoConfig]:
    name = (saved.get("algo") or {}).get("name")
    if name not in ALGORITHMS:
        raise ConfigError(f"algo.name={name!r} of the saved run is invalid; allowed: {' | '.join(sorted(ALGORITHMS))}")
    return ALGORITHMS[name]


def _only_options_of(cls: type[AlgoConfig], values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` with an ``algo`` node cut to ``cls``'s options: runs saved before each algorithm
    had its own config stored every algorithm's keys."""
    names = {f.name for f in fields(cls)}
    out = dict(values)
    if "algo" in out:
        out["algo"] = {key: value for key, value in out["algo"].items() if key in names}
    return out


def _saved_options(cls: type[AlgoConfig], saved: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`_only_options_of` a saved config, less the removed options and the keys
    :data:`PRE_OPTION_VALUES_OF` fixes for it."""
    out = _only_options_of(cls, _without_removed(saved))
    if "algo" in out and "features" not in out["algo"]:
        fixed = PRE_OPTION_VALUES_OF.get(cls.name, {})
        out["algo"] = {key: value for key, value in out["algo"].items() if key not in fixed}
    return out


def _pre_option_defaults(cls: type[AlgoConfig]) -> Any:
    """The schema of ``cls``'s runs with the values a run saved before a changed default was trained with."""
    own = {"algo": PRE_OPTION_VALUES_OF.get(cls.name, {})}
    return OmegaConf.merge(OmegaConf.structured(Config(algo=cls())), _only_options_of(cls, PRE_OPTION_VALUES), own)


def saved_config(saved: dict[str, Any]) -> Any:
    """A run's saved config on its algorithm's schema: keys it lacks get the values it was trained with,
    removed options are dropped whatever their value (they changed how a run trained, not its networks)."""
    cls = _saved_algorithm(saved)
    return OmegaConf.merge(_pre_option_defaults(cls), _saved_options(cls, saved))


# Keys that set how long a run goes on or how it is run, not what it learns: a run folder
# may be continued or skipped under another value of these, and they stay out of the
# configuration hash that names multirun folders.
BUDGET_KEYS = (
    "train.episodes", "train.time_budget_s", "train.stop_at_success", "train.resume", "train.overwrite",
    "train.progress", "train.keep_buffer", "train.checkpoint_every", "run_dir",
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
    or the earlier behaviour where the default has changed since (``PRE_OPTION_VALUES``). A removed
    option stays only where the run set it otherwise than today's code behaves (:func:`removed_options_used`),
    so that such a run never compares equal to a run of today's code."""
    cls = _saved_algorithm(saved)
    return {**comparable(_pre_option_defaults(cls)), **comparable(_saved_options(cls, saved)),
            **removed_options_used(saved)}


def config_diff(saved: Any, requested: Any) -> list[str]:
    """``key: saved -> requested`` for every non-budget key that differs, sorted by key."""
    a, b = comparable_saved(saved), comparable(requested)
    missing = "(absent)"
    return [f"{key}: {a.get(key, missing)!r} -> {b.get(key, missing)!r}"
            for key in sorted(set(a) | set(b)) if a.get(key, missing) != b.get(key, missing)]


# Keys added after the hash had named multirun folders, each at the value that behaves as the
# code did before it existed: at that value a key stays out of the hash, so rerunning a sweep
# made before it finds its finished runs. A key added later goes here with its neutral value.
HASH_NEUTRAL: dict[str, Any] = {"algo.policy_delay": 1, "algo.buffer_steps": 0, "train.init_from": "",
                                 "exploration.agent_fraction": 1.0, "train.shield_other_turns": 1,
                                 "algo.critic_own_action": "heads", "env.backend": "torch",
                                 "algo.target_entropy_weight": None, "algo.alpha_lr": 0.01,
                                 "train.shield_penalty": 0.0, "algo.shield_imitation": 0.0,
                                 "train.shield_anneal_episodes": 0, "train.margin_shaping": 0.0}


def config_hash(cfg: Any) -> str:
    """Eight hex digits naming ``comparable(cfg)``: the same for the same run, whatever the budget,
    whatever keys were added since at their neutral value (``HASH_NEUTRAL``) and whatever keys were
    removed since (``REMOVED_OPTIONS``: one that the hash covered counts at its neutral value)."""
    flat = comparable(cfg)
    for key, option in REMOVED_OPTIONS.items():  # absent today; a saved config may hold it at its neutral value
        if option.budget or flat.get(key, option.neutral) == option.neutral:
            flat.pop(key, None)
            if flat.get("algo.name") in option.hashed_by:
                flat[key] = option.neutral
    flat = {key: value for key, value in flat.items() if not (key in HASH_NEUTRAL and value == HASH_NEUTRAL[key])}
    text = json.dumps(flat, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def _config_hash_resolver(*, _root_: DictConfig) -> str:
    return config_hash(_root_)


def config_group_options(group: str) -> str:
    """The options of a config group in ``conf/`` (``2u1o, 3u2o, ...``), for the ``--help`` texts;
    the algorithms' schemas, stored beside their YAML files, are left out."""
    names = (p.name.removesuffix(".yaml") for p in resources.files("code_torchrl.conf").joinpath(group).iterdir())
    return ", ".join(sorted((name for name in names if not name.startswith("_") and name != "__init__.py"),
                            key=natural_key))


def natural_key(name: str) -> list[int | str]:
    """Sort key that orders numbers by value: ``2u1o, 3u2o, ..., 16u8o``, not ``16u8o, 2u1o, ...``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def register_group_options_resolver() -> None:
    """``${code_group_options:<group>}`` for the ``--help`` templates."""
    if not OmegaConf.has_resolver("code_group_options"):
        OmegaConf.register_new_resolver("code_group_options", config_group_options)


def register_configs() -> None:
    """Register the schema so ``conf/config.yaml`` can extend it (``defaults: [schema]``), and
    the ``${code_config_hash:}`` resolver that makes multirun folders unique per config (each
    algorithm's ``algo/<name>_schema`` is stored when it registers)."""
    cs = ConfigStore.instance()
    cs.store(name="schema", node=Config)
    if not OmegaConf.has_resolver("code_config_hash"):
        OmegaConf.register_new_resolver("code_config_hash", _config_hash_resolver)
    register_group_options_resolver()


def composition_error(err: ConfigCompositionException) -> str:
    """Hydra's composition error in one line; a key the chosen algorithm lacks names the keys it has,
    a removed option the commit that last had it."""
    cause = err.__cause__
    object_type = getattr(cause, "object_type", None)
    removed = REMOVED_OPTIONS.get(getattr(cause, "full_key", None) or "")
    note = f" (an option removed after commit {removed.last_commit})" if removed else ""
    if isinstance(cause, OmegaConfBaseException) and object_type in ALGORITHMS.values():
        options = ", ".join(sorted(f.name for f in fields(object_type)))
        return f"{cause.full_key} is not an option of algo={object_type.name}{note}; its options: {options}"
    first, *rest = [line.strip() for line in str(err).splitlines() if line.strip()]
    if isinstance(cause, OmegaConfBaseException):
        return f"{first} {str(cause.msg).splitlines()[0]}{note}"
    if rest and rest[0].startswith("Available options"):  # a group option that does not exist
        options = [o for o in rest[1:] if not o.startswith("Config search path") and "=" not in o]
        return f"{first}; {rest[0].lower()} {', '.join(o for o in options if not o.endswith('_schema'))}"
    return " ".join([first, *rest])


def check_device(device: str, key: str = "device") -> None:
    """``device`` must name a device this torch build can use (a CPU-only torch has no ``cuda``)."""
    _check(device == "cpu" or device.startswith("cuda"), key, device, "cpu | cuda | cuda:N")
    if device.startswith("cuda"):
        index = device.partition(":")[2]
        _check(index == "" or index.isdigit(), key, device, "cpu | cuda | cuda:N")
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        _check(count > 0, key, device,
               "cpu (torch.cuda.is_available() is False: this torch build or machine has no GPU)")
        _check(index == "" or int(index) < count, key, device, f"cpu | cuda | cuda:0 ... cuda:{count - 1}")


def validate(cfg: Any) -> None:
    """Check choices and ranges that types alone cannot express.

    Environment values (the reward mode ``reward`` too) are checked by ``SwarmAvoidanceEnv``
    itself when the app builds it, still before any work; they are not repeated here. The
    algorithm's own values are checked by its config's ``check``.
    """
    _check(cfg.algo.name in ALGORITHMS, "algo.name", cfg.algo.name, " | ".join(sorted(ALGORITHMS)))
    schema = OmegaConf.get_type(cfg.algo) if isinstance(cfg.algo, DictConfig) else None
    if schema in ALGORITHMS.values() and schema is not ALGORITHMS[cfg.algo.name]:
        _check(False, "algo.name", cfg.algo.name, f"{schema.name!r} (another algorithm is chosen with algo=<name>)")
    algo_config(cfg.algo).check()
    check_device(cfg.device)
    _check(cfg.logger in LOGGERS, "logger", cfg.logger, " | ".join(LOGGERS))
    positive = {
        "train.episodes": cfg.train.episodes, "train.num_envs": cfg.train.num_envs,
        "train.eval_every": cfg.train.eval_every, "train.eval_episodes": cfg.train.eval_episodes,
        "train.checkpoint_every": cfg.train.checkpoint_every, "train.threads": cfg.train.threads,
        "exploration.anneal_episodes": cfg.exploration.anneal_episodes,
    }
    for key, value in positive.items():
        _check(value > 0, key, value, "> 0")
    _check(0.0 <= cfg.exploration.eps_end <= cfg.exploration.eps_start <= 1.0, "exploration.eps_start/eps_end",
           (cfg.exploration.eps_start, cfg.exploration.eps_end), "0 <= eps_end <= eps_start <= 1")
    _check(cfg.exploration.noise_std >= 0, "exploration.noise_std", cfg.exploration.noise_std, ">= 0")
    _check(0.0 < cfg.exploration.agent_fraction <= 1.0, "exploration.agent_fraction",
           cfg.exploration.agent_fraction, "a float in (0, 1]")
    if not ALGORITHMS[cfg.algo.name].noise_exploration:  # only its default, which changes nothing
        neutral = ExplorationConfig.__dataclass_fields__["agent_fraction"].default
        _check(cfg.exploration.agent_fraction == neutral, "exploration.agent_fraction", cfg.exploration.agent_fraction,
               f"{neutral} with algo={cfg.algo.name} (it explores by its own policy, not by exploration noise)")
    _check(cfg.train.collector_workers >= 0
           and (cfg.train.collector_workers == 0 or cfg.train.num_envs % cfg.train.collector_workers == 0),
           "train.collector_workers", cfg.train.collector_workers, ">= 0 and dividing train.num_envs")
    _check(cfg.train.shield_buffer >= 0.0, "train.shield_buffer", cfg.train.shield_buffer, "a float >= 0 (metres)")
    _check(cfg.train.shield_other_turns >= 1, "train.shield_other_turns", cfg.train.shield_other_turns, "an int >= 1")
    _check(cfg.train.shield_penalty >= 0.0, "train.shield_penalty", cfg.train.shield_penalty, "a float >= 0")
    _check(cfg.train.margin_shaping >= 0.0, "train.margin_shaping", cfg.train.margin_shaping, "a float >= 0")
    _check(cfg.train.shield_anneal_episodes >= 0, "train.shield_anneal_episodes", cfg.train.shield_anneal_episodes,
           "an int >= 0 (0: the shield flies every training episode)")
    _check(cfg.train.safety_margin >= 0.0, "train.safety_margin", cfg.train.safety_margin, "a float >= 0 (metres)")
    _check(cfg.train.warmup_episodes >= 0, "train.warmup_episodes", cfg.train.warmup_episodes, ">= 0")
    _check(cfg.train.time_budget_s >= 0, "train.time_budget_s", cfg.train.time_budget_s, ">= 0 (0 = no limit)")
    _check(0.0 <= cfg.train.stop_at_success <= 1.0, "train.stop_at_success", cfg.train.stop_at_success,
           "a success rate in [0, 1] (0 = never stop early)")
    _check(not (cfg.train.resume and cfg.train.overwrite), "train.resume/overwrite", (True, True),
           "at most one of them true")
