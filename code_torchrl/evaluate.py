"""``code-eval``: Table 2 of the paper for any policies on the same seeded episodes.

    code-eval                                              # E2Coop, ORCA, APF, straight on 100 3U2O episodes
    code-eval policies=[runs/3u2o-ave/code/seed0/checkpoint.pt,e2coop] episodes=100
    code-eval env=2u1o policies=[apf,straight] episodes=20 batch_envs=20 out_dir=/tmp/eval

A policy is a planner name (``e2coop | orca | apf | straight | random``) or the path
of a ``code-train`` checkpoint (its actor acts deterministically). Every policy runs on
the same episodes: chunks of ``batch_envs`` episodes, chunk ``c`` seeded with
``seed + c`` (the default ``batch_envs=1`` gives episode ``e`` the seed ``seed + e``).

Reported per policy (JSON + a markdown table; several policies → one side-by-side table):

- reaction time per decision (ms, mean ± std over steps): wall time of the policy call
  alone (``time.perf_counter``, ``torch.set_num_threads(threads)``, default 1) divided by
  the decisions it produced (environments × UAVs); with ``batch_envs=1`` this is the
  per-UAV latency of one swarm's decision. ``reaction_ms_planning`` divides by the UAV
  decisions that needed planning instead (E2Coop's PSO runs), over calls with any;
- energy cost: the curvature integral ``E_n = ∫|S''(p)| dp`` (e_v = 1) of each UAV's
  trajectory, which for the environment's straight segments with heading changes is
  the total turning ``Σ|Δheading|`` in radians; the table shows the per-episode sum
  over UAVs (mean ± std), the JSON also the per-UAV mean;
- d_U2O / d_U2U: mean over episodes of the minimum UAV–obstacle / UAV–UAV distance
  before any collision (swept distances of the steps before the colliding step);
- collision rate (in the JSON also split by the pair that collided: UAV–obstacle,
  UAV–UAV; an episode with both counts in both), success rate, mean episode reward.
"""
from __future__ import annotations

import json
import logging
import math
import os
import platform
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import hydra
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from code_torchrl.checkpoint import load_checkpoint
from code_torchrl.config import ConfigError, EnvConfig, check_device, register_group_options_resolver
from code_torchrl.environment import make_env
from code_torchrl.evaluation import SHIELD_COUNTS, run_episodes, shield_share
from code_torchrl.planners import PLANNERS, ActorPolicy, Policy, ShieldedPolicy, make_planner
from code_torchrl.runfolder import remove_if_empty
from code_torchrl.trained_actor import actor_spec

SHIELD_PREFIX = "shield:"  # policies=[shield:PATH | shield:PLANNER]: the actor or planner through models.OneStepShield
LAST_PREFIX = "last:"  # policies=[last:PATH]: the run's final actor instead of the one chosen on validation seeds

PAPER_TABLE2 = {
    "E2Coop (paper)": {"reaction_s": "0.48 ± 0.05", "energy": "134.88 ± 8.3", "d_u2o": "38.70", "d_u2u": "40.31",
                       "collision": "0"},
    "CoDe (paper)": {"reaction_s": "0.007 ± 0.01", "energy": "75.93 ± 31.8", "d_u2o": "19.83", "d_u2u": "28.26",
                     "collision": "3%"},
}


@dataclass
class E2CoopConfig:
    # authors | project: every step as the authors' code runs it, or as this project had it;
    # trigger/field/arc/cost/pso/init override one step (null: the variant's), see
    # code_torchrl/planners/e2coop.py
    variant: str = "authors"
    trigger: Optional[str] = None
    field: Optional[str] = None
    arc: Optional[str] = None
    cost: Optional[str] = None
    pso: Optional[str] = None
    init: Optional[str] = None
    particles: int = 200
    iterations: int = 100
    n_points: int = 20
    alpha: float = 0.95
    pixel: float = 1.0
    jitter: float = 0.02
    init_spread: float = 0.3
    collision_weight: float = 1.0
    safety_margin: float = 10.0
    seed: int = 0


@dataclass
class APFConfig:
    k_att: float = 1.0
    k_rep: float = 2.0e6
    rho0_obstacle: float = 50.0
    rho0_uav: float = 25.0
    lookahead: float = 0.0


@dataclass
class ORCAConfig:
    time_horizon: float = 5.0
    max_neighbors: int = 10
    uav_margin: float = 1.0
    obstacle_margin: float = 10.0


@dataclass
class RandomConfig:
    seed: int = 0


@dataclass
class PlannerConfigs:
    e2coop: E2CoopConfig = field(default_factory=E2CoopConfig)
    apf: APFConfig = field(default_factory=APFConfig)
    orca: ORCAConfig = field(default_factory=ORCAConfig)
    random: RandomConfig = field(default_factory=RandomConfig)


@dataclass
class EvalConfig:
    env: EnvConfig = field(default_factory=lambda: EnvConfig(name="3u2o", n_uavs=3, n_obstacles=2))
    policies: list[str] = field(default_factory=lambda: ["e2coop", "orca", "apf", "straight"])
    # metres beyond the safety distances that a ``shield:PATH`` or ``shield:PLANNER`` policy keeps
    # (models.OneStepShield)
    shield_buffer: float = 1.0
    # turns of each sensed UAV that the shield checks (1: it keeps its velocity; k > 1: the worst of k)
    shield_other_turns: int = 1
    planners: PlannerConfigs = field(default_factory=PlannerConfigs)
    reward: str = "ave"
    episodes: int = 100
    seed: int = 20_240_000
    batch_envs: int = 1
    threads: int = 1
    device: str = "cpu"
    progress: bool = True
    out_dir: str = "."


@dataclass
class FigureConfig:
    env: EnvConfig = field(default_factory=lambda: EnvConfig(name="3u2o", n_uavs=3, n_obstacles=2))
    policies: list[str] = field(default_factory=lambda: ["e2coop", "straight"])
    planners: PlannerConfigs = field(default_factory=PlannerConfigs)
    reward: str = "ave"
    seed: int = 20_240_000
    times: list[float] = field(default_factory=lambda: [5.0, 10.0, 15.0])
    shield_buffer: float = 1.0  # as code-eval's, for ``shield:PATH`` policies
    shield_other_turns: int = 1  # as code-eval's
    gif: bool = True
    fps: int = 4
    zoom: bool = True
    threads: int = 1
    device: str = "cpu"
    out_dir: str = "."


def register_eval_configs() -> None:
    """The schemas of code-eval and the figures; their --help lists only the groups they use
    (``${code_group_options:env}``: conf/ also holds code-train's algo/ and experiment/)."""
    cs = ConfigStore.instance()
    cs.store(name="eval_schema", node=EvalConfig)
    cs.store(name="figure_schema", node=FigureConfig)
    register_group_options_resolver()


register_eval_configs()


class EvalError(ValueError):
    """A problem with the evaluation request, reported in one line."""


# ---------------------------------------------------------------------- policies
def scenario_name(n_uavs: int, n_obstacles: int) -> str:
    return f"{n_uavs}U{n_obstacles}O"


def check_checkpoint(path: str, n_uavs: int, n_obstacles: int) -> dict[str, Any]:
    """The checkpoint's config; :class:`EvalError` if missing, or trained on another scenario with an
    actor whose weights fix the swarm size (a set encoder's actor, ``algo.actor_encoder=set``, flies any)."""
    p = Path(path)
    if not p.is_file():
        raise EvalError(
            f"policy {path!r} is neither a planner ({' | '.join(PLANNERS)}) nor an existing checkpoint file"
        )
    try:
        state = load_checkpoint(p)
    except ValueError as err:
        raise EvalError(str(err)) from None
    config = state.get("config") if isinstance(state, dict) else None
    if not isinstance(config, dict) or "env" not in config:
        raise EvalError(f"checkpoint {path!r} has no run config; is it a code-train checkpoint?")
    cn, cm = int(config["env"]["n_uavs"]), int(config["env"]["n_obstacles"])
    if (cn, cm) != (n_uavs, n_obstacles) and actor_spec(state).encoder != "set":
        raise EvalError(
            f"checkpoint {path!r} was trained on {scenario_name(cn, cm)} (n_uavs={cn}, n_obstacles={cm}) but the "
            f"scenario is {scenario_name(n_uavs, n_obstacles)} (n_uavs={n_uavs}, n_obstacles={n_obstacles}), and its "
            f"flat actor's weights fix the swarm size; evaluate it with a matching env, pick a "
            f"{scenario_name(n_uavs, n_obstacles)} checkpoint, or train with algo.actor_encoder=set"
        )
    return config


def build_policy(spec: str, cfg: Any) -> Policy:
    """A planner by name (with its ``cfg.planners.<name>`` settings) or a checkpoint's actor."""
    if spec in PLANNERS:
        kwargs = OmegaConf.to_container(cfg.planners[spec], resolve=True) if spec in cfg.planners else {}
        try:
            return make_planner(spec, **kwargs)
        except ImportError as err:
            raise EvalError(str(err)) from None
    path, shielded, which = checkpoint_of(spec)
    if path in PLANNERS:  # shield:PLANNER (check_policies refused last:PLANNER)
        return ShieldedPolicy(build_policy(path, cfg), buffer=float(cfg.shield_buffer),
                              other_turns=int(cfg.shield_other_turns))
    config = check_checkpoint(path, cfg.env.n_uavs, cfg.env.n_obstacles)
    name = (config.get('algo', {}).get('name', 'actor') + ("+shield" if shielded else "")
            + ("@last" if which == "last" else ""))
    return ActorPolicy.from_checkpoint(path, device=cfg.device, label=f"{name}:{path}",
                                       shield_buffer=cfg.shield_buffer if shielded else None,
                                       shield_other_turns=int(cfg.shield_other_turns),
                                       swarm=(int(cfg.env.n_uavs), int(cfg.env.n_obstacles)), which=which)


def checkpoint_of(spec: str) -> tuple[str, bool, str]:
    """(checkpoint path, flown through the one-step shield, ``"best"`` or ``"last"`` actor) of a policy
    spec ``PATH`` with the prefixes ``shield:`` and ``last:`` in either order (``shield:last:PATH``)."""
    shielded = last = False
    while True:
        if spec.startswith(SHIELD_PREFIX) and not shielded:
            spec, shielded = spec[len(SHIELD_PREFIX):], True
        elif spec.startswith(LAST_PREFIX) and not last:
            spec, last = spec[len(LAST_PREFIX):], True
        else:
            return spec, shielded, "last" if last else "best"


def check_policies(cfg: Any) -> None:
    """Fail fast, before any episode runs, on an unknown policy or a mismatched checkpoint."""
    if not cfg.policies:
        raise EvalError("policies is empty; give at least one of " + " | ".join(PLANNERS) + " or a checkpoint path")
    for spec in cfg.policies:
        path, shielded, which = checkpoint_of(spec)
        if path in PLANNERS and which == "last":
            raise EvalError(f"policy {spec!r} is invalid: last: names a checkpoint's final actor; a planner has none "
                            f"(allowed: {path} or {SHIELD_PREFIX}{path})")
        if path not in PLANNERS:
            check_checkpoint(path, cfg.env.n_uavs, cfg.env.n_obstacles)
        elif path == "orca":
            try:
                import rvo2  # noqa: F401  (the optional orca extra: only checked for when asked for)
            except ImportError:
                raise EvalError("policy 'orca' needs the RVO2 library: "
                                "pip install -c constraints.txt -e '.[orca]'") from None
    if not cfg.shield_buffer >= 0:
        raise EvalError(f"shield_buffer={cfg.shield_buffer} is invalid; allowed: metres >= 0")
    if not (isinstance(cfg.shield_other_turns, int) and cfg.shield_other_turns >= 1):
        raise EvalError(f"shield_other_turns={cfg.shield_other_turns} is invalid; allowed: an int >= 1")
    if cfg.episodes < 1 or cfg.batch_envs < 1 or cfg.threads < 1:
        raise EvalError(f"episodes={cfg.episodes}, batch_envs={cfg.batch_envs}, threads={cfg.threads}: "
                        "all must be >= 1")


def check_device_and_out_dir(cfg: Any) -> None:
    """A usable ``device`` and an ``out_dir`` that is or can become a folder, before any episode runs."""
    try:
        check_device(cfg.device)
    except ConfigError as err:
        raise EvalError(str(err)) from None
    check_out_dir(cfg.out_dir)


def check_out_dir(out_dir: str) -> None:
    """``out_dir`` must be a folder that exists or can be made: checked before any episode runs."""
    path = Path(out_dir).absolute()
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir():
        raise EvalError(f"out_dir={str(out_dir)!r} is invalid: {str(existing)!r} is a file, not a folder; "
                        "allowed: an existing folder or a new one")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise EvalError(f"out_dir={str(out_dir)!r} is invalid: {str(existing)!r} is not writable; "
                        "allowed: a writable folder")


def make_eval_env(cfg: Any, batch: int, seed: int, policy: Policy, record: bool = False):
    """The scenario of ``cfg`` for ``policy`` (with its recurrent state if it is a trained actor)."""
    actor = policy.actor if isinstance(policy, ActorPolicy) else None
    env = make_env(cfg, batch, seed, actor)
    env.base_env.record_trajectories = record
    return env


# ---------------------------------------------------------------------- evaluation
def _mean_std(x: torch.Tensor) -> tuple[float, float]:
    x = x.double().flatten()
    if x.numel() == 0:
        return float("nan"), float("nan")
    return float(x.mean()), float(x.std()) if x.numel() > 1 else 0.0


def evaluate_policy(cfg: Any, spec: str, bar: tqdm | None = None) -> tuple[str, dict[str, Any]]:
    """Run one policy on ``cfg.episodes`` seeded episodes; returns (label, summary)."""
    policy = build_policy(spec, cfg)
    E, chunk = int(cfg.episodes), int(cfg.batch_envs)
    parts: list[dict[str, torch.Tensor]] = []
    env = None
    for c in range(math.ceil(E / chunk)):
        size = min(chunk, E - c * chunk)
        if env is None or env.batch_size[0] != size:
            env = make_eval_env(cfg, size, int(cfg.seed) + c, policy)
        parts.append(run_episodes(env, policy, int(cfg.seed) + c, int(cfg.env.max_steps)))
        if bar is not None:
            bar.update(size)
    cat = {key: torch.cat([p[key] for p in parts]) for key in parts[0]}
    per_decision_ms = cat["call_s"] / cat["decisions"] * 1e3
    sel = cat["planned"] > 0
    planning_ms = cat["call_s"][sel] / cat["planned"][sel] * 1e3
    energy_ep = cat["energy"].sum(-1)
    # Why an episode failed: it collided, or it ended early otherwise (a UAV left the arena),
    # or it ran out of time; with the success rate these four rates sum to 1.
    failed = ~cat["success"] & ~cat["collision"]
    ran_out = cat["steps"] >= int(cfg.env.max_steps)
    summary = {
        "policy": spec,
        "episodes": E,
        "reaction_ms_mean": _mean_std(per_decision_ms)[0],
        "reaction_ms_std": _mean_std(per_decision_ms)[1],
        "reaction_ms_p50": float(per_decision_ms.median()),
        "reaction_ms_planning_mean": _mean_std(planning_ms)[0],
        "reaction_ms_planning_std": _mean_std(planning_ms)[1],
        "planned_decision_fraction": float(cat["planned"].sum() / cat["decisions"].sum()),
        "policy_calls": int(cat["call_s"].numel()),
        "energy_episode_mean": _mean_std(energy_ep)[0],
        "energy_episode_std": _mean_std(energy_ep)[1],
        "energy_uav_mean": float(cat["energy"].double().mean()),
        "d_u2o_mean": float(cat["min_dist_u2o_safe"].double().mean()),
        "d_u2u_mean": float(cat["min_dist_u2u_safe"].double().mean()),
        "d_u2o_incl_collision_step_mean": float(cat["min_dist_u2o"].double().mean()),
        "d_u2u_incl_collision_step_mean": float(cat["min_dist_u2u"].double().mean()),
        "collision_rate": float(cat["collision"].double().mean()),
        # which pair collided: the minimum distance (colliding step included) below the safety distance
        "collision_u2o_rate": float((cat["collision"] & (cat["min_dist_u2o"] < float(cfg.env.d_obs))).double().mean()),
        "collision_u2u_rate": float((cat["collision"] & (cat["min_dist_u2u"] < float(cfg.env.d_v2v))).double().mean()),
        "success_rate": float(cat["success"].double().mean()),
        "exit_rate": float((failed & ~ran_out).double().mean()),
        "timeout_rate": float((failed & ran_out).double().mean()),
        # how far a failing swarm got: the share of UAVs at their target when the episode ended
        "arrival_rate": float(cat["arrived"].double().mean()),
        "episode_reward_mean": _mean_std(cat["episode_reward"])[0],
        "episode_reward_std": _mean_std(cat["episode_reward"])[1],
        "steps_mean": float(cat["steps"].double().mean()),
        "path_length_uav_mean": float(cat["path_length"].double().mean()),
    }
    if SHIELD_COUNTS[0] in cat:  # the share of UAV decisions the shield changed, the mean size of a change
        summary.update(shield_share(*(cat[key] for key in SHIELD_COUNTS)))
    return getattr(policy, "name", spec), summary


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), for the machine line of measurements."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(threads: int) -> dict[str, Any]:
    return {"cpu": cpu_model(), "logical_cpus": os.cpu_count(), "torch_threads": threads, "torch": torch.__version__,
            "python": platform.python_version(), "platform": platform.platform()}


def _finite_or_none(value: Any) -> Any:
    """JSON has no NaN: undefined statistics (e.g. no planning decision at all) become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


def _ms(mean: Any, std: Any) -> str:
    if mean is None or not math.isfinite(mean):
        return "—"
    return f"{mean:.3f} ± {std:.3f}"


def markdown_table(results: dict[str, dict[str, Any]], scenario: str, reward: str) -> str:
    """One side-by-side markdown table of Table 2's metrics."""
    lines = [
        f"| {scenario}, r_{reward} | reaction time / decision (ms) | per planning decision (ms) "
        "| energy cost (rad / episode) | d_U2O (m) | d_U2U (m) | collision rate | success rate | episode reward "
        "| left the arena | timed out | UAVs arrived | shield changed (share of decisions, mean size) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in results.items():
        lines.append(
            f"| {label} | {_ms(r['reaction_ms_mean'], r['reaction_ms_std'])} | "
            f"{_ms(r['reaction_ms_planning_mean'], r['reaction_ms_planning_std'])} | "
            f"{r['energy_episode_mean']:.2f} ± {r['energy_episode_std']:.2f} | "
            f"{r['d_u2o_mean']:.2f} | {r['d_u2u_mean']:.2f} | "
            f"{r['collision_rate']:.0%} | {r['success_rate']:.0%} | "
            f"{r['episode_reward_mean']:.2f} ± {r['episode_reward_std']:.2f} | "
            f"{r['exit_rate']:.0%} | {r['timeout_rate']:.0%} | {r['arrival_rate']:.0%} | "
            + (f"{r['shield_share']:.2%}, {r['shield_change']:.2f} |" if "shield_share" in r else "– |")
        )
    return "\n".join(lines) + "\n"


def run_evaluation(cfg: Any) -> dict[str, Any]:
    """Evaluate every policy of ``cfg`` and write ``results.json`` and ``table.md`` to ``cfg.out_dir``."""
    check_policies(cfg)
    check_device_and_out_dir(cfg)
    torch.set_num_threads(int(cfg.threads))
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = {}
    for spec in cfg.policies:
        with tqdm(total=int(cfg.episodes), desc=str(spec)[:24], unit="ep", disable=not cfg.progress,
                  dynamic_ncols=True) as bar:
            label, summary = evaluate_policy(cfg, spec, bar)
        k = 2
        base_label = label
        while label in results:
            label, k = f"{base_label}#{k}", k + 1
        results[label] = summary
    scenario = scenario_name(int(cfg.env.n_uavs), int(cfg.env.n_obstacles))
    table = markdown_table(results, scenario, cfg.reward)
    payload = {
        "scenario": scenario, "env": cfg.env.name, "reward": cfg.reward, "episodes": int(cfg.episodes),
        "seed": int(cfg.seed), "batch_envs": int(cfg.batch_envs), "machine": machine_info(int(cfg.threads)),
        "command": " ".join(["code-eval", *sys.argv[1:]]),
        "config": OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg),
        "results": results,
        "paper_table2": PAPER_TABLE2,
        "notes": {
            "reaction_ms": "policy-call wall time / (environments x UAVs) per step; mean and std over steps",
            "reaction_ms_planning": "policy-call wall time / UAV decisions that needed planning, over calls with any",
            "energy": "curvature integral = total heading change (rad); table: sum over UAVs per episode",
            "d_u2o/d_u2u": "mean over episodes of the minimum swept distance over the steps before any collision",
        },
    }
    payload = _finite_or_none(payload)
    (out / "results.json").write_text(json.dumps(payload, indent=2, sort_keys=True, allow_nan=False))
    (out / "table.md").write_text(table)
    return payload


@hydra.main(version_base="1.3", config_path="pkg://code_torchrl.conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    try:
        payload = run_evaluation(cfg)
    except (EvalError, ValueError, FileNotFoundError, RuntimeError, OSError) as err:
        print(f"code-eval: error: {err}", file=sys.stderr)
        sys.exit(2)
    finally:  # Hydra makes its run folder before anything is checked; out_dir=elsewhere leaves it empty
        remove_if_empty(HydraConfig.get().runtime.output_dir, stop=Path.cwd())
    out = Path(cfg.out_dir)
    print(markdown_table(payload["results"], payload["scenario"], payload["reward"]), end="")
    print(f"code-eval: wrote {out / 'results.json'} and {out / 'table.md'}")


if __name__ == "__main__":
    main()
