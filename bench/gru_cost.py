"""What the actor's GRU costs in an update: one forward with its backward against the forward alone.

The actor's network (``GRUActorNet``: a linear encoder, ``nn.GRU``, a head) on the 3U2O preset's
replayed batch, ``[32 episodes x 3 UAVs, T + 1 steps, features]``, one torch thread, CPU time per
call: with the backward (the online actor of an update) and without gradients (the target actor),
for each ``--steps``; ``--compile`` adds the same module under ``torch.compile`` (inductor).

    python bench/gru_cost.py                    # T + 1 = 61 (the horizon) and 26 (a trained 3U2O episode)
    python bench/gru_cost.py --compile
"""
from __future__ import annotations

import argparse
import time

import torch

from code_torchrl.models import GRUActorNet


def cpu_ms(call, repeats: int) -> float:
    call()
    start = time.process_time()
    for _ in range(repeats):
        call()
    return 1000 * (time.process_time() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[61, 26], help="sequence lengths T + 1")
    parser.add_argument("--rows", type=int, default=96, help="sequences: episodes x UAVs")
    parser.add_argument("--features", type=int, default=40, help="the actor's input width (3U2O: V * 8)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--compile", action="store_true", help="also under torch.compile")
    args = parser.parse_args()
    if min(*args.steps, args.rows, args.features, args.repeats) < 1:
        raise SystemExit("gru_cost: --steps, --rows, --features and --repeats must be >= 1")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = GRUActorNet(args.features, hidden_size=32, gru_size=32)
    variants = {"eager": net}
    if args.compile:
        variants["torch.compile"] = torch.compile(net, dynamic=True)
    print("| module | T + 1 | forward + backward (CPU ms) | forward, no gradient (CPU ms) |")
    print("|---|---|---|---|")
    for name, module in variants.items():
        for steps in args.steps:
            x = torch.randn(args.rows, steps, args.features)

            def train_pass():
                module(x)[0].sum().backward()

            def target_pass():
                with torch.no_grad():
                    module(x)

            train_ms, target_ms = cpu_ms(train_pass, args.repeats), cpu_ms(target_pass, args.repeats)
            print(f"| {name} | {steps} | {train_ms:.1f} | {target_ms:.1f} |")


if __name__ == "__main__":
    main()
