"""When and how a trained swarm collides: the steps of its collisions, the pair, and whether it saw it coming.

    python bench/collision_anatomy.py runs/mission/3u2o-ave/code/seed0-<hash>/checkpoint.pt --episodes 200

Flies the deterministic actor of a checkpoint on ``--episodes`` seeded episodes (the
validation seed of training by default) in one batched environment and reports, for the
episodes that ended in a collision: which pair collided (UAV–obstacle, UAV–UAV), the step
it happened at, and whether an obstacle was in the view of some UAV during the
``--lookback`` steps before. It answers "does the policy fail to see or fail to act?",
which the success and collision rates alone do not.
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter

import torch

from code_torchrl.config import saved_config
from code_torchrl.environment import make_env
from code_torchrl.models import make_policy
from code_torchrl.trained_actor import load_actor


def anatomy(checkpoint: str, episodes: int, seed: int, lookback: int, which: str) -> dict:
    actor, saved = load_actor(checkpoint, which=which)
    cfg = saved_config(saved)
    env = make_env(cfg, episodes, seed, actor)
    base = env.base_env
    n, horizon = base.n_uavs, cfg.env.max_steps
    policy = make_policy(actor)
    td = env.reset()
    running = torch.ones(episodes, dtype=torch.bool)
    end: dict[str, torch.Tensor] = {}
    seen_obstacle = []  # [t] -> [B]: some UAV sees some obstacle at step t
    with torch.no_grad():
        for _ in range(horizon):
            td = policy(td)
            seen_obstacle.append(td["agents", "visible"][:, :, n:].flatten(1).any(1))
            td = env.step(td)
            nxt = td["next"]
            done = nxt["done"].squeeze(-1) & running
            for key in ("collision", "success", "steps", "min_dist_u2o", "min_dist_u2u"):
                value = nxt["metrics", key]
                end[key] = torch.where(done, value, end.get(key, torch.zeros_like(value)))
            running &= ~done
            if not running.any():
                break
            td = env.step_mdp(td)
    seen = torch.stack(seen_obstacle)  # [T, B]
    collided = end["collision"].nonzero().flatten().tolist()
    steps = [int(end["steps"][b]) for b in collided]
    with_obstacle = [b for b in collided if float(end["min_dist_u2o"][b]) < base.d_obs]
    between_uavs = [b for b in collided if float(end["min_dist_u2u"][b]) < base.d_v2v]
    in_view = [b for b in collided
               if bool(seen[max(0, int(end["steps"][b]) - lookback): int(end["steps"][b]), b].any())]
    return {
        "episodes": episodes, "success": int(end["success"].sum()), "collisions": len(collided),
        "with_obstacle": len(with_obstacle), "between_uavs": len(between_uavs), "obstacle_in_view": len(in_view),
        "collision_steps": dict(sorted(Counter(steps).items())),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=2_000_003,
                        help="episode seed (default: training's validation seed)")
    parser.add_argument("--lookback", type=int, default=4,
                        help="steps before a collision searched for an obstacle in view")
    parser.add_argument("--actor", choices=("best", "last"), default="last")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.lookback < 1:
        sys.exit(f"collision_anatomy: --episodes={args.episodes} and --lookback={args.lookback} must be >= 1")
    torch.set_num_threads(1)
    try:
        out = anatomy(args.checkpoint, args.episodes, args.seed, args.lookback, args.actor)
    except FileNotFoundError as err:
        sys.exit(f"collision_anatomy: {err}")
    c = out["collisions"]
    print(f"{args.checkpoint} ({args.actor} actor), {out['episodes']} episodes: "
          f"{out['success']} successes, {c} collisions")
    if c:
        print(f"  with an obstacle: {out['with_obstacle']}, between UAVs: {out['between_uavs']}; "
              f"an obstacle in view during the {args.lookback} steps before: {out['obstacle_in_view']} of {c}")
        print(f"  collision step: count  {out['collision_steps']}")


if __name__ == "__main__":
    main()
