"""Collection throughput against the number of collector worker processes.

    python bench/collector_workers.py --workers 0 1 2 --env 3u2o --num-envs 16 --batches 20

Runs the training application's collector (``code_torchrl.train.make_collector``) with
the CoDe policy (GRU actor + exploration) and reports complete episodes and env-steps per
second. ``0`` collects in this process; ``k`` uses TorchRL's multi-process collection
with ``k`` workers. It pays once there are cores for the workers beyond the one the
learner uses; run it on the machine you train on.
"""
from __future__ import annotations

import argparse
import os
import time

import torch
from hydra import compose, initialize_config_module

from code_torchrl.algorithms import build_learner
from code_torchrl.environment import make_env
from code_torchrl.train import make_collector


def measure(env_name: str, num_envs: int, workers: int, batches: int) -> tuple[float, float]:
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfg = compose("config", overrides=[f"env={env_name}", f"train.num_envs={num_envs}",
                                           f"train.collector_workers={workers}", "run_dir=/tmp/unused"])
    env = make_env(cfg, num_envs, cfg.seed)
    learner = build_learner(cfg, env)
    env.append_transform(learner.actor.make_primer())
    collector = make_collector(cfg, env, learner)
    batches_iter = iter(collector)
    next(batches_iter)  # start-up (worker processes, first resets) is not timed
    episodes = steps = 0
    start = time.perf_counter()
    for _ in range(batches):
        batch = next(batches_iter)
        episodes += batch.shape[0]
        steps += int(batch.get(("collector", "mask")).sum())
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return episodes / elapsed, steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--env", default="3u2o")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--batches", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"{os.cpu_count()} logical CPUs, scenario {args.env}, {args.num_envs} episodes per batch, "
          f"load average {os.getloadavg()[0]:.2f}\n")
    print("| collector workers | episodes/s | env-steps/s (agent team) |")
    print("|---|---|---|")
    for workers in args.workers:
        if workers and args.num_envs % workers:
            raise SystemExit(f"--workers {workers} does not divide --num-envs {args.num_envs}")
        eps, steps = measure(args.env, args.num_envs, workers, args.batches)
        print(f"| {workers if workers else '0 (in process)'} | {eps:.1f} | {steps:,.0f} |")


if __name__ == "__main__":
    main()
