"""The workspace's row stride (``envs/workspace.py``, ``batch_stride``): CPU time per environment of the
compiled step and of ``env.rollout``, with the rows B apart (dense) and B + 16 apart (padded).

At batch sizes whose rows are a multiple of 1 KB apart (B = 256, 512, 1024, ...) every number of one
environment sits at the same offset in its page, and a read behind a write at the same offset in
another page waits for the write (4K aliasing). The padded stride is what the workspace uses at those
sizes; the dense one is what it used before (set here by replacing ``batch_stride``). Both are timed
in one process, alternating, each the best of ``--repeats``:

- ``step``: the compiled step alone (``NativeKernel.step_into``) into two reused output slots, the
  kernel's time without the rollout around it;
- ``rollout``: ``env.rollout(60, zero_policy, auto_reset=True, break_when_any_done=False)``.

    python bench/batch_stride.py                          # B = 1000 1024 1040 2048
    python bench/batch_stride.py --batch-sizes 1024 --repeats 9
"""
from __future__ import annotations

import argparse
import time

import torch

from code_torchrl.envs import SwarmAvoidanceEnv, workspace
from code_torchrl.envs.rollout import DirectRollout

PADDED = workspace.batch_stride


def make_env(B: int, padded: bool) -> SwarmAvoidanceEnv:
    workspace.batch_stride = PADDED if padded else (lambda B: B)
    try:
        return SwarmAvoidanceEnv(3, 2, batch_size=B, seed=0, backend="native")
    finally:
        workspace.batch_stride = PADDED


def time_step(env: SwarmAvoidanceEnv, steps: int) -> float:
    """CPU seconds per compiled step, into two output slots used in turn."""
    B = env.batch_size[0]
    layout = DirectRollout(env)._layout()
    slots = [[torch.zeros((B, *shape), dtype=dtype) for shape, dtype in layout.values()] for _ in range(2)]
    finished = torch.empty(B, dtype=torch.int64)
    zero = torch.zeros(B, env.n_uavs)
    env.reset()
    t0 = time.thread_time()
    for t in range(steps):
        env._native.step_into(zero, env._metric, slots[t % 2], finished=finished)
    return (time.thread_time() - t0) / steps


def time_rollout(env: SwarmAvoidanceEnv, steps: int) -> float:
    """CPU seconds per step of ``env.rollout`` with auto-reset and a zero policy."""
    zero = torch.zeros(env.batch_size[0], env.n_uavs, 1)
    t0 = time.thread_time()
    env.rollout(steps, lambda td: td.set(("agents", "action"), zero), auto_reset=True, break_when_any_done=False)
    return (time.thread_time() - t0) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1000, 1024, 1040, 2048])
    parser.add_argument("--repeats", type=int, default=7, help="timed runs of each; the best is reported")
    args = parser.parse_args()
    torch.set_num_threads(1)
    SwarmAvoidanceEnv(3, 2, backend="native")  # build the compiled kernel before timing
    print("| B | rows apart (dense / padded) | step, ns per env (dense) | (padded) | rollout, ns per env-step "
          "(dense) | (padded) | rollout env-steps/s (padded) |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for B in args.batch_sizes:
        envs = {padded: make_env(B, padded) for padded in (False, True)}
        best = {(kind, padded): float("inf") for kind in ("step", "rollout") for padded in (False, True)}
        for padded, env in envs.items():  # warm-up: the build, the allocator, the scenario pool
            time_step(env, 5), time_rollout(env, 10)
        for _ in range(args.repeats):
            for padded, env in envs.items():
                best["step", padded] = min(best["step", padded], time_step(env, 40))
                best["rollout", padded] = min(best["rollout", padded], time_rollout(env, 60))
        ns = {key: val / B * 1e9 for key, val in best.items()}
        print(f"| {B} | {B} / {workspace.batch_stride(B)} | {ns['step', False]:.0f} | {ns['step', True]:.0f} "
              f"| {ns['rollout', False]:.0f} | {ns['rollout', True]:.0f} | {B / best['rollout', True] / 1e6:.2f} M |",
              flush=True)


if __name__ == "__main__":
    main()
