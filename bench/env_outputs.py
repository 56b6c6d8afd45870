"""Record every output of the environment on fixed inputs, or compare against a recording.

A check that a change to the reset or step path changes no number: run ``record`` with
the code before the change, ``compare`` with the code after it; every tensor of every
case must be exactly equal (same keys, dtypes, shapes and values, NaN = NaN).

Cases: scenarios 2U1O, 3U2O and 5U3O (plus option variants) at B = 1, 5, 64 and 256 (and a rollout at B = 1024);
``env.rollout`` with auto-reset (partial resets inside the rollout), with
``break_when_any_done=True`` and ``break_when_all_done`` (frozen environments), under
TorchRL's ``Collector`` with an ``InitTracker`` (the training data path), a full
``env.reset`` after reseeding, and the generator's state after each case. Actions are
uniform in [-1.2, 1.2] from a fixed generator (values beyond ±1 exercise the clamp).

    python bench/env_outputs.py record /tmp/env_outputs.pt
    python bench/env_outputs.py compare /tmp/env_outputs.pt
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, TransformedEnv

from code_torchrl.envs import SwarmAvoidanceEnv

SCENARIOS = {
    "2u1o": dict(n_uavs=2, n_obstacles=1),
    "3u2o": dict(n_uavs=3, n_obstacles=2),
    "5u3o": dict(n_uavs=5, n_obstacles=3),
    "3u2o_options": dict(n_uavs=3, n_obstacles=2, observe_time=True, reward="min", fov_deg=360.0,
                         leave_arena="terminate", timeout="terminate", absorbing_success=True, r_energy=0.1,
                         r_exit=-1.0, reward_direction="original", max_steps=30),
    "4u0o": dict(n_uavs=4, n_obstacles=0, n_waypoints=1),
}
BATCHES = (1, 5, 64, 256)


def random_policy(n: int, seed: int) -> Callable[[TensorDictBase], TensorDictBase]:
    gen = torch.Generator().manual_seed(seed)

    def policy(td: TensorDictBase) -> TensorDictBase:
        B = td.batch_size[0]
        return td.set(("agents", "action"), torch.rand(B, n, 1, generator=gen) * 2.4 - 1.2)

    return policy


def flat(td: TensorDictBase, prefix: str) -> dict[str, torch.Tensor]:
    return {f"{prefix}/{'.'.join((k,) if isinstance(k, str) else k)}": v.clone()
            for k, v in td.items(include_nested=True, leaves_only=True)}


def run_cases() -> dict[str, torch.Tensor]:
    torch.set_num_threads(1)
    out: dict[str, torch.Tensor] = {}
    for name, kwargs in SCENARIOS.items():
        n = kwargs["n_uavs"]
        for B in BATCHES:
            tag = f"{name}/B{B}"
            env = SwarmAvoidanceEnv(batch_size=B, seed=11, **kwargs)
            out.update(flat(env.rollout(150, random_policy(n, 1), auto_reset=True, break_when_any_done=False),
                            f"{tag}/rollout"))
            # a second rollout continuing from the first one's state (no reset at the start)
            out.update(flat(env.rollout(40, random_policy(n, 2), auto_reset=False, break_when_any_done=False,
                                        tensordict=env.reset()), f"{tag}/rollout2"))
            out[f"{tag}/rng_state"] = env.rng.get_state().clone()
            out.update(flat(env.rollout(80, random_policy(n, 3), auto_reset=True, break_when_any_done=True),
                            f"{tag}/stop_any"))
            out.update(flat(env.rollout(80, random_policy(n, 4), auto_reset=True, break_when_any_done=False,
                                        break_when_all_done=True), f"{tag}/stop_all"))
            env.set_seed(5)
            out.update(flat(env.reset(), f"{tag}/reset"))
            out.update(flat(env.rollout(100, random_policy(n, 5), auto_reset=False, break_when_any_done=False,
                                        tensordict=env.reset()), f"{tag}/rollout3"))
            # the training data path: an InitTracker and TorchRL's collector, padded episodes
            tenv = TransformedEnv(SwarmAvoidanceEnv(batch_size=B, seed=7, **kwargs), Compose(InitTracker()))
            collector = Collector(tenv, random_policy(n, 6), frames_per_batch=B * 8, total_frames=-1,
                                  trajs_per_batch=B, traj_format="padded")
            for i, batch in enumerate(collector):
                out.update(flat(batch, f"{tag}/collector{i}"))
                if i == 2:
                    break
            collector.shutdown()
    # a large batch: partial resets of a small share of the environments on most steps
    for name in ("3u2o", "5u3o"):
        kwargs = SCENARIOS[name]
        env = SwarmAvoidanceEnv(batch_size=1024, seed=13, **kwargs)
        out.update(flat(env.rollout(60, random_policy(kwargs["n_uavs"], 8), auto_reset=True, break_when_any_done=False),
                        f"{name}/B1024/rollout"))
    return out


def compare(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> list[str]:
    bad = [f"only in the recording: {k}" for k in sorted(set(a) - set(b))]
    bad += [f"only in this run: {k}" for k in sorted(set(b) - set(a))]
    for k in sorted(set(a) & set(b)):
        x, y = a[k], b[k]
        if x.dtype != y.dtype or x.shape != y.shape:
            bad.append(f"{k}: {x.dtype}{list(x.shape)} vs {y.dtype}{list(y.shape)}")
        elif not torch.equal(x, y) and not (x.is_floating_point()
                                            and torch.equal(x.nan_to_num(1e30), y.nan_to_num(1e30))
                                            and torch.equal(x.isnan(), y.isnan())):
            bad.append(f"{k}: values differ (max |diff| {(x.double() - y.double()).abs().max().item():.3g})")
    return bad


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=("record", "compare"))
    parser.add_argument("path")
    args = parser.parse_args()
    outputs = run_cases()
    if args.mode == "record":
        torch.save(outputs, args.path)
        print(f"recorded {len(outputs)} tensors to {args.path}")
        return
    bad = compare(torch.load(args.path), outputs)
    print(f"compared {len(outputs)} tensors: {'all equal' if not bad else f'{len(bad)} differ'}")
    for line in bad[:40]:
        print("  " + line)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
