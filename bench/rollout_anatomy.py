"""Where ``env.rollout`` with auto-reset spends its time: CPU time per step of its parts.

Wraps the parts of one rollout step in CPU-time counters (``time.thread_time``, so time spent
waiting for a core on a shared machine is left out): the kernel's step, TorchRL's ``EnvBase.step``
around it, the new episodes of the finished environments (their scenarios drawn from the pool,
written into the workspace and observed), putting their rows into the next root tensordict, and
TorchRL's stacking of the steps into ``[B, T]``; the rest (the policy, ``step_mdp``, TorchRL's loop)
is what remains of the total. Nested parts are included in their parents.

    python bench/rollout_anatomy.py --backend native --batch-size 1024
"""
from __future__ import annotations

import argparse
import time
from typing import Callable

import torch
from tensordict import LazyStackedTensorDict
from torchrl.envs import EnvBase

from code_torchrl.envs import SwarmAvoidanceEnv, spawn, swarm
from code_torchrl.envs.kernel import BatchedKernel
from code_torchrl.envs.native import NativeKernel

PARTS = [  # (label, owner, attribute); nested parts after their parents
    ("env.step_and_maybe_reset", swarm.SwarmAvoidanceEnv, "step_and_maybe_reset"),
    ("  EnvBase.step", EnvBase, "step"),
    ("    kernel step", None, "step"),
    ("  new episodes (draw, write, observe)", swarm.SwarmAvoidanceEnv, "_start_episodes"),
    ("    scenario draws for the pool", spawn.Spawner, "draw_all"),
    ("    workspace writes", spawn.Spawner, "write"),
    ("  reset rows into the next root", swarm, "put_reset_rows"),
    ("stacking into [B, T]", LazyStackedTensorDict, "maybe_dense_stack"),
]


def instrument(owner, name: str, label: str, spent: dict[str, float]) -> None:
    """Replace ``owner.name`` (a function, a method or a classmethod, looked up as the caller does)
    with one that adds its CPU time to ``spent[label]``."""
    inner: Callable = getattr(owner, name)

    def timed(*args, **kwargs):
        t0 = time.thread_time()
        try:
            return inner(*args, **kwargs)
        finally:
            spent[label] = spent.get(label, 0.0) + time.thread_time() - t0

    setattr(owner, name, timed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", choices=["torch", "native"], default="native")
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=60, help="steps per rollout")
    parser.add_argument("--rollouts", type=int, default=3, help="timed rollouts (after two untimed ones)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    B = args.batch_size
    env = SwarmAvoidanceEnv(3, 2, batch_size=B, seed=0, backend=args.backend)
    zero = torch.zeros(B, 3, 1)

    def policy(td):
        return td.set(("agents", "action"), zero)

    for _ in range(2):  # warm-up: the pool, the allocator
        env.rollout(args.steps, policy, auto_reset=True, break_when_any_done=False)
    spent: dict[str, float] = {}
    kernel_owner = NativeKernel if args.backend == "native" else BatchedKernel
    for label, owner, name in PARTS:
        instrument(kernel_owner if owner is None else owner, name, label, spent)
    t0 = time.thread_time()
    for _ in range(args.rollouts):
        env.rollout(args.steps, policy, auto_reset=True, break_when_any_done=False)
    total = time.thread_time() - t0
    n = args.rollouts * args.steps
    print(f"backend={args.backend} B={B}: {total / n * 1e6:,.0f} µs of CPU time per step "
          f"({B * n / total / 1e6:.2f} M env-steps/s), of which:")
    print("| part | µs per step | share |")
    print("|---|---:|---:|")
    for label, _, _ in PARTS:
        value = spent.get(label, 0.0) / n
        print(f"| {label} | {value * 1e6:,.0f} | {value / (total / n):.0%} |")


if __name__ == "__main__":
    main()
