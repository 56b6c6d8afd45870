"""Where one gradient update of a code-train run spends its CPU time, phase by phase and op by op.

Each configuration runs in a fresh process on one thread (as ``train.threads=1`` trains): it
collects ``--episodes`` episodes of the 3U2O preset (``+preset=3u2o``, no updates) to fill the
replay buffer, then times ``--updates`` updates, each on a fresh replayed batch as training
takes them, split into: drawing the batch, the loss's forward pass (the recurrent actor over the
padded episodes, the critics, the counterfactual queries), the backward pass, and the
clipping, Adam and target steps. ``--ops`` adds torch.profiler's table of the ops that take
the most CPU time over the same updates.

    python bench/update_profile.py                                  # flat and set critic, 3U2O preset
    python bench/update_profile.py --critics set --ops 15           # with the top 15 ops
    python bench/update_profile.py --override algo.actor_encoder=set env=5u3o
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, time
import torch
from hydra import compose, initialize_config_module
from code_torchrl.algorithms.learner import LOSS_TERMS
from code_torchrl.train import Trainer

critic, episodes, updates, ops, run_dir = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
overrides = sys.argv[6:]
with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
    cfg = compose("config", overrides=[
        "+preset=3u2o", f"algo.critic_encoder={critic}", f"train.episodes={episodes}",
        f"train.warmup_episodes={episodes + 1}", "train.eval_every=100000", "train.checkpoint_every=100000",
        "train.progress=false", "logger=csv", "train.threads=1", f"run_dir={run_dir}", *overrides])
trainer = Trainer(cfg)
trainer.run()
learner, buffer = trainer.learner, trainer.buffer
torch.manual_seed(0)
phases = dict.fromkeys(("sample", "forward", "backward", "optimiser"), 0.0)
# the loss forward's parts, timed by wrapping the loss's methods (the outermost call of each counts)
PARTS = ("actor_rollout", "_value_loss", "q_with_own_actions", "update_baseline")
parts = dict.fromkeys(PARTS, 0.0)
loss = learner.loss
def timed(table, name, function):
    # ``function`` adding its CPU time to ``table[name]`` (the outermost call of nested ones counts)
    def call(*args, **kwargs):
        t = time.process_time()
        try:
            return function(*args, **kwargs)
        finally:
            table[name] += time.process_time() - t
    return call
for name in PARTS:
    if hasattr(loss, name):
        setattr(loss, name, timed(parts, name, getattr(loss, name)))
loss.forward = timed(phases, "forward", loss.forward)
torch.autograd.backward = timed(phases, "backward", torch.autograd.backward)  # what Tensor.backward calls

def one_update():  # as training takes it: a fresh replayed batch, then Learner.update
    t = time.process_time()
    batch = buffer.sample()
    t1 = time.process_time(); phases["sample"] += t1 - t
    before = phases["forward"] + phases["backward"]
    learner.update(batch)
    phases["optimiser"] += time.process_time() - t1 - (phases["forward"] + phases["backward"] - before)

for _ in range(3):  # warm-up: allocator, lazy state
    one_update()
for table_ in (phases, parts):
    table_.update(dict.fromkeys(table_, 0.0))
start = time.process_time()
for _ in range(updates):
    one_update()
total = time.process_time() - start
result = {"cpu_ms": 1000 * total / updates, **{k: 1000 * v / updates for k, v in phases.items()},
          **{f"part{k}": 1000 * v / updates for k, v in parts.items()}}
table = ""
if ops:
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(min(updates, 10)):
            one_update()
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=ops)
print(json.dumps({**result, "batch_episodes": int(cfg.algo.batch_episodes), "max_steps": int(cfg.env.max_steps),
                  "table": table}))
"""


def measure(critic: str, episodes: int, updates: int, ops: int, overrides: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", CHILD, critic, str(episodes), str(updates), str(ops), tmp,
                              *overrides],
                             capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, check=False)
    if out.returncode != 0:
        tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
        sys.exit(f"update_profile: the measurement of critic={critic} failed: {tail}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--critics", nargs="+", default=["flat", "set"], choices=["flat", "set"])
    parser.add_argument("--episodes", type=int, default=64, help="episodes collected before the timed updates")
    parser.add_argument("--updates", type=int, default=20, help="timed updates per configuration")
    parser.add_argument("--ops", type=int, default=0, help="rows of torch.profiler's op table (0: none)")
    parser.add_argument("--override", nargs="*", default=[], help="more Hydra overrides of the run config")
    args = parser.parse_args()
    if args.episodes < 32 or args.updates < 1 or args.ops < 0:
        sys.exit(f"update_profile: --episodes {args.episodes} / --updates {args.updates} / --ops {args.ops} are "
                 "invalid; allowed: --episodes >= 32 (one replayed batch), --updates >= 1, --ops >= 0")
    rows = [(critic, measure(critic, args.episodes, args.updates, args.ops, args.override)) for critic in args.critics]
    print("| critic | CPU ms per update | draw the batch | loss forward | backward | clip + Adam + targets + Python |")
    print("|---|---|---|---|---|---|")
    for critic, r in rows:
        share = lambda key: f"{r[key]:.1f} ({100 * r[key] / r['cpu_ms']:.0f} %)"  # noqa: E731
        print(f"| {critic} | {r['cpu_ms']:.1f} | {share('sample')} | {share('forward')} | {share('backward')} | "
              f"{share('optimiser')} |")
    print("\nthe loss forward's parts (CPU ms per update; the actor rollouts are the online and, for the TD "
          "target, the target actor's; the value loss holds the critics' regression and targets):\n")
    names = [k for k in rows[0][1] if k.startswith("part")]
    print("| critic | " + " | ".join(k[4:].strip("_") for k in names) + " |")
    print("|---|" + "---|" * len(names))
    for critic, r in rows:
        print(f"| {critic} | " + " | ".join(f"{r[k]:.1f}" for k in names) + " |")
    for critic, r in rows:
        if r["table"]:
            print(f"\ncritic={critic} ({r['batch_episodes']} episodes of up to {r['max_steps']} steps per batch)\n")
            print(r["table"])


if __name__ == "__main__":
    main()
