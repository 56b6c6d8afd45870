"""Trained actors with and without the one-step safety shield, and the shield's share of their flight.

For every checkpoint, its validation-chosen and its last actor fly the run's own test
episodes (``train.eval_seed``, ``train.eval_episodes``: the episodes ``code-train``
reports), or with ``--seed S --episodes N`` N episodes of seed S (validation episodes no
run has seen, for choices), without the shield and through ``models.OneStepShield`` with
each ``--buffers`` value; ``--straight`` adds the path follower through the shield on the
first run's episodes, the shield's share without any learning. Prints one markdown row per
actor and setting: mean ± std and the IQM with its 95 % bootstrap CI across the runs
(rliable, the ``stats`` extra) of success, collisions, energy, steps and, through the
shield, the share of UAV decisions it changed.

    python bench/shield.py runs/final/3u2o-ave-upe2/seed*/checkpoint.pt --buffers 0 1 2 --straight
    python bench/shield.py runs/s30/base/seed*/checkpoint.pt --seed 30000000 --episodes 200 --straight
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential

from code_torchrl.checkpoint import load_checkpoint
from code_torchrl.config import saved_config
from code_torchrl.environment import make_env
from code_torchrl.evaluation import evaluate, summarise
from code_torchrl.models import OneStepShield, make_policy
from code_torchrl.planners import make_planner
from code_torchrl.report import iqm_ci
from code_torchrl.trained_actor import load_actor

COLUMNS = ("success_rate", "collision_rate", "energy", "steps", "shield_share")


def _fly(env, policy, seed: int, horizon: int, buffer: float | None) -> dict[str, float]:
    if buffer is not None:
        policy = TensorDictSequential(policy, OneStepShield.for_env(env, buffer=buffer))
    with torch.no_grad():
        return summarise(evaluate(env, policy, seed, horizon))


def measure(checkpoints: list[str], buffers: list[float], straight: bool, seed: int | None = None,
            episodes: int | None = None) -> dict[tuple[str, str], list[dict[str, float]]]:
    """(actor, setting) -> one summary per checkpoint; setting ``"none"`` or ``"shield <buffer> m"``;
    the run's test episodes, or ``episodes`` of ``seed``."""
    out: dict[tuple[str, str], list[dict[str, float]]] = defaultdict(list)
    for path in checkpoints:
        for which in ("best", "last"):
            actor, raw = load_actor(path, which=which)
            cfg = saved_config(raw)
            at, count = (cfg.train.eval_seed, cfg.train.eval_episodes) if seed is None else (seed, episodes)
            env = make_env(cfg, count, at, actor)
            for buffer in [None, *buffers]:
                row = _fly(env, make_policy(actor), at, cfg.env.max_steps, buffer)
                out[(which, "none" if buffer is None else f"shield {buffer:g} m")].append(row)
                print(f"{path} {which} {buffer}: " + ", ".join(f"{k} {row.get(k, 0.0):.3f}" for k in COLUMNS),
                      file=sys.stderr)
    if straight:
        cfg = saved_config(load_checkpoint(checkpoints[0])["config"])
        at, count = (cfg.train.eval_seed, cfg.train.eval_episodes) if seed is None else (seed, episodes)
        env = make_env(cfg, count, at)
        for buffer in [None, *buffers]:
            out[("straight path", "none" if buffer is None else f"shield {buffer:g} m")].append(
                _fly(env, make_planner("straight").bind(env), at, cfg.env.max_steps, buffer))
    return out


def _cell(values: list[float]) -> str:
    """mean ± std and the IQM [95 % CI] of one column over the runs."""
    t = torch.tensor(values, dtype=torch.float64)
    text = f"{t.mean():.2f} ± {t.std():.2f}" if len(values) > 1 else f"{t.mean():.2f}"
    stats = iqm_ci(values) if len(values) > 1 else None
    return text + (f", IQM {stats[0]:.2f} [{stats[1]:.2f}, {stats[2]:.2f}]" if stats else "")


def table(results: dict[tuple[str, str], list[dict[str, float]]]) -> str:
    lines = ["| actor | shield | runs | success | collisions | energy (rad) | steps | shield changed "
             "| success per run |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (which, setting), rows in results.items():
        # the shield's share in per cent: it changes a few decisions in a hundred
        cells = [_cell([r[k] * (100 if k == "shield_share" else 1) for r in rows]) if k in rows[0] else "–"
                 for k in COLUMNS]
        per_run = ", ".join(f"{r['success_rate']:.2f}" for r in rows)
        lines.append(f"| {which} | {setting} | {len(rows)} | " + " | ".join(cells) + f" | {per_run} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--buffers", type=float, nargs="+", default=[1.0], help="metres beyond the safety distances")
    parser.add_argument("--straight", action="store_true", help="also the path follower through the shield")
    parser.add_argument("--seed", type=int, default=None, help="fly these episodes instead of each run's test ones")
    parser.add_argument("--episodes", type=int, default=200, help="episodes of --seed")
    args = parser.parse_args(argv)
    if any(not b >= 0 for b in args.buffers):
        raise SystemExit(f"bench/shield.py: --buffers {args.buffers} is invalid; allowed: metres >= 0")
    if args.episodes < 1:
        raise SystemExit(f"bench/shield.py: --episodes {args.episodes} is invalid; allowed: an int >= 1")
    missing = [p for p in args.checkpoints if not Path(p).is_file()]
    if missing:
        raise SystemExit(f"bench/shield.py: checkpoint {missing[0]!r} is not a file; allowed: code-train checkpoints")
    torch.set_num_threads(1)
    print(table(measure(args.checkpoints, args.buffers, args.straight, args.seed, args.episodes)))


if __name__ == "__main__":
    main()
