"""Trained actors with and without the one-step safety shield, on each run's held-back test episodes.

For every checkpoint, its validation-chosen and its last actor fly the run's own test
episodes (``train.eval_seed``, ``train.eval_episodes``: the episodes ``code-train``
reports) without the shield and through ``models.OneStepShield`` with each ``--buffers``
value; ``--straight`` adds the path follower through the shield on the first run's
episodes, the shield's share without any learning. Prints one markdown row per run,
actor and setting, then mean ± std and the IQM with its 95 % bootstrap CI across the runs
(rliable, the ``stats`` extra).

    python bench/shield.py runs/final/3u2o-ave-upe2/seed*/checkpoint.pt --buffers 0 1 2 --straight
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

COLUMNS = ("success_rate", "collision_rate", "energy", "steps")


def _fly(env, policy, cfg, buffer: float | None) -> dict[str, float]:
    if buffer is not None:
        policy = TensorDictSequential(policy, OneStepShield.for_env(env, buffer=buffer))
    with torch.no_grad():
        return summarise(evaluate(env, policy, cfg.train.eval_seed, cfg.env.max_steps))


def measure(checkpoints: list[str], buffers: list[float], straight: bool) -> dict[tuple[str, str], list[dict[str, float]]]:
    """(actor, setting) -> one summary per checkpoint; setting ``"none"`` or ``"shield <buffer> m"``."""
    out: dict[tuple[str, str], list[dict[str, float]]] = defaultdict(list)
    for path in checkpoints:
        for which in ("best", "last"):
            actor, raw = load_actor(path, which=which)
            cfg = saved_config(raw)
            env = make_env(cfg, cfg.train.eval_episodes, cfg.train.eval_seed, actor)
            for buffer in [None, *buffers]:
                row = _fly(env, make_policy(actor), cfg, buffer)
                out[(which, "none" if buffer is None else f"shield {buffer:g} m")].append(row)
                print(f"{path} {which} {buffer}: " + ", ".join(f"{k} {row[k]:.3f}" for k in COLUMNS), file=sys.stderr)
    if straight:
        cfg = saved_config(load_checkpoint(checkpoints[0])["config"])
        env = make_env(cfg, cfg.train.eval_episodes, cfg.train.eval_seed)
        for buffer in [None, *buffers]:
            out[("straight path", "none" if buffer is None else f"shield {buffer:g} m")].append(
                _fly(env, make_planner("straight").bind(env), cfg, buffer))
    return out


def _cell(values: list[float]) -> str:
    t = torch.tensor(values, dtype=torch.float64)
    text = f"{t.mean():.2f} ± {t.std():.2f}" if len(values) > 1 else f"{t.mean():.2f}"
    stats = iqm_ci(values) if len(values) > 1 else None
    return text + (f", IQM {stats[0]:.2f} [{stats[1]:.2f}, {stats[2]:.2f}]" if stats else "")


def table(results: dict[tuple[str, str], list[dict[str, float]]]) -> str:
    lines = ["| actor | shield | runs | test success | collisions | energy (rad) | steps | success per run |",
             "|---|---|---|---|---|---|---|---|"]
    for (which, setting), rows in results.items():
        cells = [_cell([r[k] for r in rows]) for k in COLUMNS]
        per_run = ", ".join(f"{r['success_rate']:.2f}" for r in rows)
        lines.append(f"| {which} | {setting} | {len(rows)} | " + " | ".join(cells) + f" | {per_run} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--buffers", type=float, nargs="+", default=[1.0], help="metres beyond the safety distances")
    parser.add_argument("--straight", action="store_true", help="also the path follower through the shield")
    args = parser.parse_args(argv)
    if any(not b >= 0 for b in args.buffers):
        raise SystemExit(f"bench/shield.py: --buffers {args.buffers} is invalid; allowed: metres >= 0")
    missing = [p for p in args.checkpoints if not Path(p).is_file()]
    if missing:
        raise SystemExit(f"bench/shield.py: checkpoint {missing[0]!r} is not a file; allowed: code-train checkpoints")
    torch.set_num_threads(1)
    print(table(measure(args.checkpoints, args.buffers, args.straight)))


if __name__ == "__main__":
    main()
