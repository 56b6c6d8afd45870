"""One prepared check of the whole pipeline on a device (a GPU when one is lent), in a few minutes.

1. ``check_env_specs`` of the swarm environment on the device;
2. the throughput of ``env.step`` and of ``env.rollout`` (auto-reset, no early stop) at ``--batch``;
3. the CPU-or-device time of one gradient update of the 3U2O preset (``Learner.update`` on a
   replayed batch, after the device has been synchronised);
4. a short training of the 3U2O preset (``+preset=3u2o``, ``--episodes`` episodes) on the device, to
   its summary: every layer (env, collector, replay, loss, evaluation) on the device, end to end.

Prints one JSON line per part and exits non-zero on the first failure, so that a run on a lent
machine says at once what works there. Without a GPU, ``--device cpu`` runs the same path:

    python bench/device_check.py                                   # cuda (refused in one line without one)
    python bench/device_check.py --device cpu --batch 64 --episodes 32 --updates 2
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

import torch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def check_specs(device: torch.device) -> dict:
    from torchrl.envs.utils import check_env_specs

    from code_torchrl.envs import SwarmAvoidanceEnv

    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, batch_size=[4], device=device, seed=0)
    check_env_specs(env)
    return {"part": "check_env_specs", "ok": True, "device": str(env.device)}


def env_throughput(device: torch.device, batch: int, steps: int) -> dict:
    from code_torchrl.envs import SwarmAvoidanceEnv

    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, batch_size=[batch], device=device, seed=0)
    td = env.reset()
    td["agents", "action"] = torch.zeros(batch, 3, 1, device=device)
    for _ in range(3):  # warm-up
        td = env.step_mdp(env.step(td))
        td["agents", "action"] = torch.zeros(batch, 3, 1, device=device)
    sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        td = env.step_mdp(env.step(td))
        td["agents", "action"] = torch.zeros(batch, 3, 1, device=device)
    sync(device)
    step_rate = batch * steps / (time.perf_counter() - start)

    def zero(tensordict):
        return tensordict.set(("agents", "action"), torch.zeros(batch, 3, 1, device=device))

    env.rollout(3, zero, auto_reset=True, break_when_any_done=False)
    sync(device)
    start = time.perf_counter()
    env.rollout(steps, zero, auto_reset=True, break_when_any_done=False)
    sync(device)
    rollout_rate = batch * steps / (time.perf_counter() - start)
    return {"part": "env", "batch": batch, "env_step_per_s": round(step_rate), "env_rollout_per_s": round(rollout_rate)}


def compose(overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    from code_torchrl.config import register_configs

    register_configs()
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return hydra_compose("config", overrides=overrides)


def update_time(device: torch.device, updates: int, run_dir: str) -> dict:
    from code_torchrl.train import Trainer

    cfg = compose(["+preset=3u2o", f"device={device}", "train.episodes=32", "train.warmup_episodes=33",
                   "train.eval_every=100000", "train.checkpoint_every=100000", "train.progress=false",
                   "logger=csv", f"run_dir={run_dir}"])
    trainer = Trainer(cfg)
    trainer.run()
    learner, buffer = trainer.learner, trainer.buffer
    learner.update(buffer.sample())  # warm-up
    sync(device)
    start = time.perf_counter()
    for _ in range(updates):
        learner.update(buffer.sample())
    sync(device)
    return {"part": "update", "ms_per_update": round(1000 * (time.perf_counter() - start) / updates, 2),
            "batch_episodes": int(cfg.algo.batch_episodes)}


def short_training(device: torch.device, episodes: int, run_dir: str) -> dict:
    from code_torchrl.train import train

    cfg = compose(["+preset=3u2o", f"device={device}", f"train.episodes={episodes}", "train.progress=false",
                   f"train.eval_every={max(episodes // 2, 1)}", "train.eval_episodes=32", f"run_dir={run_dir}"])
    start = time.perf_counter()
    summary = train(cfg)
    return {"part": "training", "episodes": summary["episodes"], "wall_s": round(time.perf_counter() - start, 1),
            "test_success": summary["eval"]["success_rate"], "shield_share": summary["eval"].get("shield_share")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--batch", type=int, default=1024, help="environments stepped together")
    parser.add_argument("--steps", type=int, default=100, help="timed env steps")
    parser.add_argument("--updates", type=int, default=20, help="timed gradient updates")
    parser.add_argument("--episodes", type=int, default=300, help="episodes of the short training")
    args = parser.parse_args()
    from code_torchrl.config import ConfigError, check_device

    try:
        check_device(args.device)
    except ConfigError as err:
        sys.exit(f"device_check: {err}")
    if min(args.batch, args.steps, args.updates, args.episodes) < 1:
        sys.exit(f"device_check: --batch {args.batch} --steps {args.steps} --updates {args.updates} --episodes "
                 f"{args.episodes} are invalid; allowed: each >= 1")
    device = torch.device(args.device)
    print(json.dumps({"part": "machine", "device": str(device), "torch": torch.__version__,
                      "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None}), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for part in (lambda: check_specs(device), lambda: env_throughput(device, args.batch, args.steps),
                     lambda: update_time(device, args.updates, f"{tmp}/update"),
                     lambda: short_training(device, args.episodes, f"{tmp}/train")):
            print(json.dumps(part()), flush=True)


if __name__ == "__main__":
    main()
