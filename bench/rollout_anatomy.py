"""Where ``env.rollout`` with auto-reset spends its time: CPU time per step of its parts.

Wraps the parts of one rollout step in CPU-time counters (``time.thread_time``, so time spent
waiting for a core on a shared machine is left out). ``env.rollout`` (the direct rollout of
``SwarmAvoidanceEnv``, ``envs/rollout.py``): the step written into the result's buffers and the
kernel's part of it, the new episodes of the finished environments (their scenarios drawn from the
pool, written into the workspace, observed into their rows of the next root) and the root
tensordicts handed to the policy; with ``--generic``, TorchRL's ``EnvBase.rollout`` on the same
environment: ``step_and_maybe_reset``, TorchRL's ``EnvBase.step``, the kernel's step, the new
episodes, their rows put into the next root, and TorchRL's stacking of the steps into ``[B, T]``.
The rest (the policy, the loop) is what remains of the total. Nested parts are included in their
parents.

    python bench/rollout_anatomy.py --backend native --batch-size 1024
    python bench/rollout_anatomy.py --backend native --batch-size 1024 --generic
"""
from __future__ import annotations

import argparse
import time
from typing import Callable

import torch
from tensordict import LazyStackedTensorDict
from torchrl.envs import EnvBase

from code_torchrl.envs import SwarmAvoidanceEnv, rollout, spawn, swarm
from code_torchrl.envs.kernel import BatchedKernel
from code_torchrl.envs.native import NativeKernel

KERNEL = None  # the backend's kernel class, and its step method for the direct and the generic rollout
PARTS = [  # (label, owner, attribute); nested parts after their parents
    ("step into the buffers", rollout.DirectRollout, "_step_into"),
    ("  kernel step", KERNEL, "direct"),
    ("staged steps into the result", rollout.RolloutBuffers, "flush"),
    ("new episodes (draw, write, observe into the next root)", rollout.DirectRollout, "_reset_into"),
    ("  scenario draws for the pool", spawn.Spawner, "draw_all"),
    ("  workspace writes", spawn.Spawner, "write"),
    ("root tensordicts for the policy (views, carried keys)", rollout, "build"),
    ("  checking what the policy wrote", rollout, "split_root"),
    ("stacking the policy's keys", rollout.PolicyKeys, "stacked"),
]
GENERIC_PARTS = [
    ("env.step_and_maybe_reset", swarm.SwarmAvoidanceEnv, "step_and_maybe_reset"),
    ("  EnvBase.step", EnvBase, "step"),
    ("    kernel step", KERNEL, "generic"),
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
    depth = [0]  # a recursive call (``build`` of a nested tensordict) is counted in the outermost one

    def timed(*args, **kwargs):
        if depth[0]:
            return inner(*args, **kwargs)
        depth[0] += 1
        t0 = time.thread_time()
        try:
            return inner(*args, **kwargs)
        finally:
            depth[0] -= 1
            spent[label] = spent.get(label, 0.0) + time.thread_time() - t0

    setattr(owner, name, timed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", choices=["torch", "native"], default="native")
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=60, help="steps per rollout")
    parser.add_argument("--rollouts", type=int, default=3, help="timed rollouts (after two untimed ones)")
    parser.add_argument("--generic", action="store_true", help="TorchRL's EnvBase.rollout instead of env.rollout")
    args = parser.parse_args()
    torch.set_num_threads(1)
    B = args.batch_size
    env = SwarmAvoidanceEnv(3, 2, batch_size=B, seed=0, backend=args.backend)
    zero = torch.zeros(B, 3, 1)

    def policy(td):
        return td.set(("agents", "action"), zero)

    def run():
        rollout_fn = (lambda *a, **k: EnvBase.rollout(env, *a, **k)) if args.generic else env.rollout
        rollout_fn(args.steps, policy, auto_reset=True, break_when_any_done=False)

    for _ in range(2):  # warm-up: the pool, the allocator
        run()
    spent: dict[str, float] = {}
    parts = GENERIC_PARTS if args.generic else PARTS
    kernel = (NativeKernel, {"direct": "step_into", "generic": "step"}) if args.backend == "native" else \
        (BatchedKernel, {"direct": "step", "generic": "step"})
    for label, owner, name in parts:
        if owner is KERNEL:
            owner, name = kernel[0], kernel[1][name]
        instrument(owner, name, label, spent)
    t0 = time.thread_time()
    for _ in range(args.rollouts):
        run()
    total = time.thread_time() - t0
    n = args.rollouts * args.steps
    print(f"{'EnvBase.rollout' if args.generic else 'env.rollout'} backend={args.backend} B={B}: "
          f"{total / n * 1e6:,.0f} µs of CPU time per step "
          f"({B * n / total / 1e6:.2f} M env-steps/s), of which:")
    print("| part | µs per step | share |")
    print("|---|---:|---:|")
    for label, _, _ in parts:
        value = spent.get(label, 0.0) / n
        print(f"| {label} | {value * 1e6:,.0f} | {value / (total / n):.0%} |")


if __name__ == "__main__":
    main()
