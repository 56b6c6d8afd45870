"""Time, page faults and peak memory of one gradient update of the large-swarm recipe.

Each scenario runs in a fresh process, so that the peak memory is that scenario's: it trains
``--episodes`` episodes of the large-swarm recipe (``+experiment=curriculum_5u3o`` from scratch
on the scenario: set actor, set critic, the shield) to fill the replay buffer, then times
``--updates`` gradient updates on one fixed replayed batch, after one untimed update (the
default 10 include one update that computes CoDe's counterfactual baseline,
``algo.baseline_every=10``, as training does).
Prints a markdown table: wall and CPU seconds per update, minor page faults per update, both split
into the updates that compute the baseline and the others, the process's peak memory.

    python bench/update_memory.py --scenarios 3u2o 5u3o 8u4o
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, resource, sys, time
import torch
from hydra import compose, initialize_config_module
from code_torchrl.runtime import peak_memory_mb
from code_torchrl.train import Trainer

env, episodes, updates, run_dir = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
    cfg = compose("config", overrides=[
        "+experiment=curriculum_5u3o", f"env={env}", "train.init_from=", f"train.episodes={episodes}",
        f"train.warmup_episodes={episodes}", "train.eval_every=100000", "train.checkpoint_every=100000",
        "train.progress=false", "logger=csv", f"run_dir={run_dir}"])
trainer = Trainer(cfg)
trainer.run()
learner, batch = trainer.learner, trainer.buffer.sample()
learner.update(batch)
loss = learner.loss
every = int(getattr(loss, "baseline_every", 0) or 0)  # CoDe's deterministic update: the baseline's k
r0, t0, c0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter(), time.process_time()
cpu, faults, with_baseline = [], [], []
for _ in range(updates):
    with_baseline.append(every > 0 and int(loss.forward_calls) % every == 0)
    ra, ca = resource.getrusage(resource.RUSAGE_SELF), time.process_time()
    learner.update(batch)
    cpu.append(time.process_time() - ca)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - ra.ru_minflt)
r1 = resource.getrusage(resource.RUSAGE_SELF)
def mean(xs, pick):
    xs = [x for x, b in zip(xs, with_baseline) if b == pick]
    return sum(xs) / len(xs) if xs else None
print(json.dumps({"wall_s": (time.perf_counter() - t0) / updates,
                  "cpu_s": (time.process_time() - c0) / updates, "faults": (r1.ru_minflt - r0.ru_minflt) / updates,
                  "cpu_baseline_s": mean(cpu, True), "cpu_other_s": mean(cpu, False),
                  "faults_baseline": mean(faults, True), "faults_other": mean(faults, False),
                  "peak_mb": peak_memory_mb(), "valid_steps": int(batch["collector", "mask"].sum())}))
"""


def measure(env: str, episodes: int, updates: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", CHILD, env, str(episodes), str(updates), tmp],
                             capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, check=False)
    if out.returncode != 0:
        sys.exit(f"update_memory: the measurement of {env} failed: {out.stderr.strip().splitlines()[-1]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=["3u2o", "5u3o", "8u4o"])
    parser.add_argument("--episodes", type=int, default=64, help="episodes collected before the timed updates")
    parser.add_argument("--updates", type=int, default=10, help="timed updates per measurement")
    args = parser.parse_args()
    if args.episodes < 32 or args.updates < 1:
        sys.exit(f"update_memory: --episodes {args.episodes} / --updates {args.updates} are invalid; "
                 "allowed: --episodes >= 32 (one replayed batch), --updates >= 1")
    print("| scenario | s per update (wall / CPU) | page faults per update "
          "| CPU s: update with the baseline / the others | page faults: with the baseline / the others "
          "| peak memory (MB) | valid steps in the batch |")
    print("|---|---|---|---|---|---|---|")
    for env in args.scenarios:
        r = measure(env, args.episodes, args.updates)
        split = " / ".join("–" if r[k] is None else f"{r[k]:.2f}" for k in ("cpu_baseline_s", "cpu_other_s"))
        split_faults = " / ".join("–" if r[k] is None else f"{r[k]:,.0f}" for k in ("faults_baseline", "faults_other"))
        print(f"| {env.upper()} | {r['wall_s']:.2f} / {r['cpu_s']:.2f} | {r['faults']:,.0f} | {split} | "
              f"{split_faults} | {r['peak_mb']:,.0f} | {r['valid_steps']} |", flush=True)

if __name__ == "__main__":
    main()
