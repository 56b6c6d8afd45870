r"""How hard the scenarios are for policies that do not learn: straight flight and pure exploration.

``--policy straight``: every UAV follows its pre-planned path
(``env.path_following_action()``), nobody avoids anything — how often the scenario
forces an avoidance manoeuvre. ``--policy explore``: the training's exploration at
ε = 1, a heading change ``N(0, noise_std)`` clamped to [-1, 1] per UAV and step — how long
the first episodes of training last, i.e. what the replay buffer starts from.

For each scenario the script runs ``--episodes`` seeded episodes in one batch and
reports, from each environment's first finished episode, the fraction that collide (any
UAV–obstacle or UAV–UAV pair closer than the safety distance on the swept motion), reach
every target, leave the arena (a termination under ``leave_arena="terminate"``) or are
truncated, plus the mean episode length, minimum distances and the team reward the episode
collected (in all and per step: what the critic first learns the task is worth).
A scenario is ``NxM`` (the environment class's defaults, ``docs/environment.md``) or the
name of a preset in ``conf/env/`` (``2u1o`` … ``16u8o``: the values
``code-train env=NAME`` uses, composed by Hydra); ``--env KEY=VALUE`` changes an environment argument.

    python bench/scenario_difficulty.py                          # straight flight on 1x1, 2x1, 3x2, 5x3
    python bench/scenario_difficulty.py --scenarios 3x2 2x0 --episodes 1024
    python bench/scenario_difficulty.py --policy explore --scenarios 2u1o 3u2o 5u3o 8u4o --episodes 512
    python bench/scenario_difficulty.py --policy explore --scenarios 8u4o --env formation_spacing=40
    python bench/scenario_difficulty.py --policy explore --shield --scenarios 2u1o 3u2o 5u3o 8u4o 16u8o --episodes 512
    python bench/scenario_difficulty.py --policy explore --shield --scenarios 3u2o --env reward=min --env r_energy=2
    python bench/scenario_difficulty.py --policy explore --scenarios 5u3o 8u4o --agent-fraction 0.25
"""
from __future__ import annotations

import argparse
import inspect
import time
from pathlib import Path
from typing import Any

import torch
import yaml
from hydra import compose, initialize_config_module

import code_torchrl.conf
from code_torchrl.config import natural_key, register_configs
from code_torchrl.environment import env_kwargs
from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.models import EpsilonMixExploration, OneStepShield

PRESETS = Path(code_torchrl.conf.__file__).parent / "env"
POLICIES = ("straight", "explore")


def scenario_kwargs(name: str) -> dict[str, Any]:
    """Environment arguments of ``NxM`` (class defaults) or of the preset ``env=NAME``, composed as
    ``code-train`` does."""
    if (PRESETS / f"{name.lower()}.yaml").is_file():
        register_configs()
        with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
            return env_kwargs(compose("config", overrides=[f"env={name.lower()}"]))
    try:
        n, m = (int(x) for x in name.lower().split("x"))
    except ValueError:
        known = ", ".join(sorted((p.stem for p in PRESETS.glob("*.yaml")), key=natural_key))
        raise SystemExit(f"scenario_difficulty: scenario {name!r} is invalid; "
                         f"allowed: NxM (e.g. 3x2) or a preset ({known})")
    return {"n_uavs": n, "n_obstacles": m}


def env_override(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--env {text!r} is invalid; allowed: KEY=VALUE, e.g. formation_spacing=40")
    return key, yaml.safe_load(value)


def first_episode_metrics(episodes: int, seed: int, policy: str = "straight", noise_std: float = 0.5,
                          shield_buffer: float | None = None, agent_fraction: float = 1.0,
                          **scenario: Any) -> dict[str, float]:
    """``shield_buffer``: the policy's actions pass the one-step shield with that buffer, as in a
    ``train.shield=true`` run (``None``: no shield). ``agent_fraction``: the exploration option of
    that name."""
    env = SwarmAvoidanceEnv(batch_size=episodes, seed=seed, **scenario)
    shield = None if shield_buffer is None else OneStepShield.for_env(env, buffer=shield_buffer)
    # the training's exploration module at eps = 1 on a zero actor output: pure N(0, noise_std), clipped
    explore = EpsilonMixExploration(eps_init=1.0, eps_end=1.0, noise_std=noise_std, agent_fraction=agent_fraction)
    if policy == "explore":
        torch.manual_seed(seed)  # the module draws from the global generator, as in training
    td = env.reset()
    result: dict[str, torch.Tensor] = {}
    finished = torch.zeros(episodes, dtype=torch.bool)
    for t in range(env.max_steps):
        td["is_init"] = torch.full((episodes, 1), t == 0)  # what the training's InitTracker marks
        if policy == "straight":
            td["agents", "action"] = env.path_following_action()
        else:
            td["agents", "loc"] = torch.zeros(episodes, env.n_uavs, 1)
            td = explore(td)
        if shield is not None:
            td = shield(td)
        td = env.step(td)
        nxt = td["next"]
        done = nxt["done"].squeeze(-1) & ~finished
        for key in ("collision", "success", "min_dist_u2o", "min_dist_u2u", "steps", "episode_reward"):
            val = nxt["metrics", key]
            result[key] = torch.where(done, val, result.get(key, torch.zeros_like(val)))
        trunc = nxt["truncated"].squeeze(-1)
        result["truncated"] = torch.where(done, trunc, result.get("truncated", torch.zeros_like(trunc)))
        finished |= done
        if bool(finished.all()):
            break
        td = env.step_mdp(td)
    if not bool(finished.all()):
        raise RuntimeError("some episodes did not finish within max_steps")
    # with leave_arena="terminate" an exit is a termination without collision or success
    left = ~result["collision"] & ~result["success"] & ~result["truncated"]
    return {
        "collision": result["collision"].float().mean().item(),
        "left": left.float().mean().item(),
        "success": result["success"].float().mean().item(),
        "truncated": result["truncated"].float().mean().item(),
        "steps": result["steps"].float().mean().item(),
        "episode_reward": result["episode_reward"].mean().item(),
        "reward_per_step": (result["episode_reward"] / result["steps"].clamp_min(1)).mean().item(),
        "min_dist_u2o": result["min_dist_u2o"].mean().item() if env.n_obstacles else float("nan"),
        "min_dist_u2u": result["min_dist_u2u"].mean().item() if env.n_uavs > 1 else float("nan"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", nargs="+", default=["1x1", "2x1", "3x2", "5x3"],
                        help="NxM (UAVs x obstacles, class defaults) or preset names (default: 1x1 2x1 3x2 5x3)")
    parser.add_argument("--policy", choices=POLICIES, default="straight")
    parser.add_argument("--noise-std", type=float, default=0.5,
                        help="explore: the exploration noise (exploration.noise_std)")
    parser.add_argument("--agent-fraction", type=float, default=1.0,
                        help="explore: the share of UAVs that explore, drawn per episode (exploration.agent_fraction)")
    parser.add_argument("--env", type=env_override, action="append", default=[], metavar="KEY=VALUE",
                        help="an environment argument for every scenario, e.g. formation_spacing=40")
    parser.add_argument("--shield", action="store_true",
                        help="the actions pass the one-step shield (train.shield=true)")
    parser.add_argument("--shield-buffer", type=float, default=1.0, help="with --shield: metres kept beyond the "
                        "safety distances (train.shield_buffer)")
    parser.add_argument("--episodes", type=int, default=4096)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if not args.noise_std > 0:
        parser.error(f"--noise-std={args.noise_std} is invalid; allowed: a number > 0")
    if not 0 < args.agent_fraction <= 1:
        parser.error(f"--agent-fraction={args.agent_fraction} is invalid; allowed: a number in (0, 1]")
    if not args.shield_buffer >= 0:
        parser.error(f"--shield-buffer={args.shield_buffer} is invalid; allowed: metres >= 0")
    allowed = set(inspect.signature(SwarmAvoidanceEnv.__init__).parameters) - {"self", "batch_size", "seed", "device"}
    for key, _ in args.env:
        if key not in allowed:
            parser.error(f"--env {key}=... is invalid; allowed keys: {', '.join(sorted(allowed))}")
    scenarios = [{**scenario_kwargs(name), **dict(args.env)} for name in args.scenarios]
    torch.set_num_threads(args.threads)
    what = ("straight flight (path following, no avoidance)" if args.policy == "straight"
            else f"pure exploration (N(0, {args.noise_std}) heading changes, on a share {args.agent_fraction} "
                 "of the UAVs)")
    extra = "".join(f", {k}={v}" for k, v in args.env)
    if args.shield:
        extra += f", through the one-step shield (buffer {args.shield_buffer} m)"
    print(f"{what}, {args.episodes} episodes per scenario, seed {args.seed}{extra}\n")
    print("| scenario | collide | reach all targets | left the arena (terminated) | truncated | mean steps "
          "| mean min dist UAV–obstacle (m) | mean min dist UAV–UAV (m) | episode reward | reward per step |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    t0 = time.perf_counter()
    for kwargs in scenarios:
        try:
            r = first_episode_metrics(args.episodes, args.seed, args.policy, args.noise_std,
                                      args.shield_buffer if args.shield else None, args.agent_fraction, **kwargs)
        except ValueError as err:  # an out-of-range value, named by the environment
            raise SystemExit(f"scenario_difficulty: {err}")
        fmt = lambda v: "–" if v != v else f"{v:.1f}"  # noqa: E731
        label = f"{kwargs['n_uavs']}U{kwargs['n_obstacles']}O"
        print(f"| {label} | {r['collision']:.1%} | {r['success']:.1%} | {r['left']:.1%} | {r['truncated']:.1%} | "
              f"{r['steps']:.1f} | {fmt(r['min_dist_u2o'])} | {fmt(r['min_dist_u2u'])} | "
              f"{r['episode_reward']:.2f} | {r['reward_per_step']:.2f} |")
    print(f"\n({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
