"""``code-train``: train a swarm policy with Hydra, TorchRL collectors and TensorBoard.

    code-train                                   # CoDe on 2U1O, r_ave, seed 0
    code-train env=3u2o reward=min algo=vdn      # any scenario × reward × algorithm
    code-train -m seed=0,1,2                     # a multirun, one folder per configuration
    code-train train.resume=true                 # continue the run in the same folder

Data path: a ``Collector`` over the batched ``SwarmAvoidanceEnv`` yields complete
episodes (``trajs_per_batch``) → ``EpisodeReplayBuffer`` (one padded episode per row;
``StepReplayBuffer`` with ``algo.buffer_steps``) → batches of episodes → the algorithm's loss →
Adam → target update (on-policy learners, COMA, MAPPO and IPPO, skip the buffer and update on each
collected batch); per-episode metrics, losses,
ε and the gradient steps of actor and critic go to TensorBoard, checkpoints and a JSON
summary to the run folder.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import logging
import math
import os
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.errors import ConfigCompositionException
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.record.loggers import get_logger
from tqdm import tqdm

from code_torchrl.algorithms import ExplorationConfig, Learner, TaskSpec, algo_config
from code_torchrl.buffer import MASK_KEY, make_replay_buffer
from code_torchrl.checkpoint import load_checkpoint, save_checkpoint, save_json
from code_torchrl.config import ConfigError, composition_error, register_configs, validate
from code_torchrl.environment import make_env
from code_torchrl.evaluation import evaluate, shield_counts, shield_share, summarise
from code_torchrl.models import CategoricalGRUActor, OneStepShield
from code_torchrl.runfolder import CHECKPOINT, LEGACY_BUFFER, SUMMARY, RunFolder, buffer_name, remove_if_empty
from code_torchrl.runtime import peak_memory_mb
from code_torchrl.shield_feedback import MarginShaping, shield_feedback
from code_torchrl.trained_actor import load_networks

EPISODE_SCALARS = ("episode_reward", "success", "collision", "min_dist_u2o", "min_dist_u2u", "energy", "steps")
TIMERS = ("collection_s", "update_s", "evaluation_s")
# final test metrics written beside the settings, so TensorBoard's HParams view links the two
HPARAM_METRICS = {
    "hparams/test_success_rate": ("eval", "success_rate"), "hparams/test_collision_rate": ("eval", "collision_rate"),
    "hparams/test_episode_reward": ("eval", "episode_reward"),
    "hparams/test_last_success_rate": ("eval_last", "success_rate"),
    "hparams/train_last100_reward_mean": ("train_last100_reward_mean", None),
}

register_configs()


def with_safety_margin(cfg: DictConfig) -> DictConfig:
    """``cfg`` with ``train.safety_margin`` metres added to the collision distances of ``env``.

    The critic cannot place the cliff between a near miss and a collision (a step's outcome
    flips within a metre) and the actor, which climbs the critic, flies its passes at that
    cliff. Training against a larger distance puts the cliff outside the task's, while every
    evaluation keeps the task's own distances.
    """
    margin = float(cfg.train.safety_margin)
    if not margin:
        return cfg
    out = copy.deepcopy(cfg)
    out.env.d_obs = float(cfg.env.d_obs) + margin
    out.env.d_v2v = float(cfg.env.d_v2v) + margin
    return out


def episode_metrics(batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """Final metrics ``[k]`` of the ``k`` complete episodes of a padded collector batch."""
    last = batch.get(MASK_KEY).sum(-1) - 1
    rows = torch.arange(batch.shape[0], device=last.device)
    final = batch.get(("next", "metrics"))[rows, last]
    out = {key: final[key].float() for key in EPISODE_SCALARS}
    out["energy"] = final["energy"].sum(-1)
    return out


def flat_hparams(cfg: DictConfig) -> dict[str, Any]:
    """TensorBoard's hparams want a flat dict of scalars and strings."""
    flat: dict[str, Any] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, f"{prefix}{key}.")
        else:
            flat[prefix[:-1]] = node if isinstance(node, (int, float, str, bool)) else str(node)

    walk(OmegaConf.to_container(cfg, resolve=True), "")
    return flat


def make_collector(cfg: DictConfig, env: TransformedEnv, learner: Learner) -> Collector:
    """TorchRL collector yielding ``num_envs`` complete episodes per batch.

    ``train.collector_workers = 0`` steps ``env`` in this process; ``k > 0`` runs ``k``
    worker processes (TorchRL's multi-process collection), each with its own batched
    environment of ``num_envs / k`` rows seeded ``seed + 1000·(i+1)``, for machines with
    more cores (see ``bench/collector_workers.py``). Workers' environment RNG is not
    checkpointed, so a resumed multi-worker run continues with fresh worker seeds.
    """
    n, workers = cfg.train.num_envs, cfg.train.collector_workers
    common = dict(frames_per_batch=n * 8, total_frames=-1, trajs_per_batch=n, traj_format="padded")
    if workers == 0:
        return Collector(env, learner.policy, **common)
    per_worker = n // workers
    factories = [functools.partial(make_env, with_safety_margin(cfg), per_worker, cfg.seed + 1000 * (i + 1),
                                   learner.actor)
                 for i in range(workers)]
    return Collector(factories, learner.policy, num_collectors=workers, sync=True, **common)


class Trainer:
    """Owns one run: its folder, environments, learner, buffer, logger and counters.

    Everything is built and checked before the first write to the run folder, so a
    rejected command (a bad value, another config in the folder) leaves the folder as it was.
    """

    def __init__(self, cfg: DictConfig, folder: RunFolder | None = None) -> None:
        self.cfg = cfg
        self.run_dir = Path(cfg.run_dir)
        self.checkpoint_path = self.run_dir / CHECKPOINT
        if folder is None:
            folder = RunFolder(self.run_dir, overwrite=cfg.train.overwrite)
            folder.check(cfg, allow_finished=False)
        self.folder = folder
        torch.manual_seed(cfg.seed)
        torch.set_num_threads(cfg.train.threads)
        # the training episodes (train.safety_margin widens their collision distances); checks the env values
        self.env = make_env(with_safety_margin(cfg), cfg.train.num_envs, cfg.seed)
        algo, task = algo_config(cfg.algo), TaskSpec.of(self.env)
        self.actor_spec = algo.actor_spec(task)
        self.learner: Learner = algo.build(task, ExplorationConfig(**cfg.exploration))
        self.env.append_transform(self.learner.actor.make_primer())
        # periodic evaluations (and the choice of the best actor) use validation seeds;
        # the held-back test seeds are used once, for the final report of the chosen actor
        self.val_env = make_env(cfg, cfg.train.eval_episodes, cfg.train.validation_seed, self.learner.actor)
        self.test_env = make_env(cfg, cfg.train.eval_episodes, cfg.train.eval_seed, self.learner.actor)
        if cfg.train.shield:
            if isinstance(self.learner.actor, CategoricalGRUActor):
                raise ConfigError(f"train.shield=true needs a continuous actor; algo={cfg.algo.name} picks heading "
                                  "bins (its loss reads the bin it sampled)")
            # the task's distances, not train.safety_margin's widened ones
            def shield() -> OneStepShield:
                return OneStepShield.for_env(self.val_env, buffer=cfg.train.shield_buffer,
                                             other_turns=cfg.train.shield_other_turns)
            deployed = shield()
            # annealed out of collection only: validation and test fly through it as deployed
            self.collection_shield = shield() if cfg.train.shield_anneal_episodes else deployed
            self.learner.shield(self.collection_shield, evaluation=deployed)
        # what the replay learns beyond the task's reward (code_torchrl.shield_feedback): the shield's
        # corrections, and the margin shaping
        self.shield_imitation = float(getattr(self.learner.loss, "shield_imitation", 0.0))
        for key, value, needs_shield in (("train.shield_penalty", cfg.train.shield_penalty, True),
                                         ("algo.shield_imitation", self.shield_imitation, True),
                                         ("train.margin_shaping", cfg.train.margin_shaping, False)):
            if value and needs_shield and not cfg.train.shield:
                raise ConfigError(f"{key}={value} needs train.shield=true: it learns from the shield's corrections")
            if value and self.learner.on_policy:
                raise ConfigError(f"{key}={value} is invalid with algo={cfg.algo.name}: it rewrites the replayed "
                                  "episodes of an off-policy learner")
        self.shaping = None
        if cfg.train.margin_shaping:
            base = self.val_env.base_env  # the task's distances, not train.safety_margin's widened ones
            self.shaping = MarginShaping(base.rules, base.n_uavs, base.n_obstacles, cfg.train.margin_shaping,
                                         gamma=float(cfg.algo.gamma))
        if cfg.train.shield_anneal_episodes and (not cfg.train.shield or cfg.train.collector_workers):
            raise ConfigError(f"train.shield_anneal_episodes={cfg.train.shield_anneal_episodes} "
                              "needs train.shield=true "
                              "and train.collector_workers=0 (the schedule is set on this process's policy)")
        self.buffer = None if self.learner.on_policy else make_replay_buffer(
            cfg.algo.buffer_episodes, cfg.algo.buffer_steps, cfg.env.max_steps, cfg.algo.batch_episodes,
            keys=self.learner.loss.in_keys, device=cfg.device)
        self.episodes = 0
        self.updates = 0
        self.gradient_steps = {"actor": 0, "critic": 0}  # optimiser steps of each parameter group
        self.update_credit = 0.0
        self.elapsed_before = 0.0
        self.cpu_before: float | None = 0.0  # None: resumed from a checkpoint that did not count it
        self.peak_memory_before_mb = 0.0
        self.frames = 0  # environment steps of the episodes trained on (counters/total_frames)
        self.timers = dict.fromkeys(TIMERS, 0.0)
        self.recent = {key: deque(maxlen=100) for key in EPISODE_SCALARS}
        self.last_eval: dict[str, float] = {}
        self.first_success: dict[str, float] = {}
        self.stopped_at_success: float | None = None  # train.stop_at_success, once a validation reached it
        self.best: dict[str, Any] = {"score": None, "episode": -1, "actor": None}
        if cfg.train.resume and folder.checkpoint is not None:
            self._load(folder.checkpoint)
        elif cfg.train.init_from:  # a new run that starts from another run's networks
            load_networks(self.learner, cfg.train.init_from, cfg.algo.name)
        folder.commit(cfg)  # the first write
        if self.episodes:
            logging.getLogger(__name__).info("resumed from %s at episode %d", self.checkpoint_path, self.episodes)
        # TorchRL's loggers: run_dir/tensorboard/ (events) or run_dir/csv/scalars/<tag>.csv
        self.logger = get_logger(cfg.logger, logger_name=str(self.run_dir), experiment_name=cfg.logger)
        if self.episodes == 0 and cfg.logger == "csv":
            self.logger.log_hparams(flat_hparams(cfg))  # TensorBoard gets them with the test metrics at the end

    # ------------------------------------------------------------------ checkpoints
    def _save(self) -> None:
        """Buffer first, then the checkpoint that names it, then the buffers no checkpoint names.

        A kill at any point leaves a checkpoint and the buffer saved with it: a newer buffer
        without its checkpoint is never loaded (and is removed at the next start).
        """
        base = self.env.base_env
        buffer_file = None
        if not self.learner.on_policy:
            buffer_file = buffer_name(self.episodes)
            save_checkpoint(self.run_dir / buffer_file, {"buffer": self.buffer.state_dict(), "episodes": self.episodes})
        save_checkpoint(self.checkpoint_path, {
            "format": 3,
            "config": OmegaConf.to_container(self.cfg, resolve=True),
            "learner": self.learner.state_dict(),
            "buffer_file": buffer_file,
            "counters": {"episodes": self.episodes, "updates": self.updates, "update_credit": self.update_credit,
                         "elapsed": self.elapsed(), "cpu": self.cpu_time(), "peak_memory_mb": self.peak_memory_mb(),
                         "frames": self.frames, "timers": dict(self.timers),
                         "gradient_steps": dict(self.gradient_steps)},
            "recent": {key: list(values) for key, values in self.recent.items()},
            "first_success": dict(self.first_success),
            "best": dict(self.best),
            "rng": {"torch": torch.get_rng_state(), "env": base.rng.get_state()},
            "actor_spec": dataclasses.asdict(self.actor_spec),  # code_torchrl.trained_actor rebuilds the actor from it
        })
        self.folder.remove_stale(keep=buffer_file)
        (self.run_dir / LEGACY_BUFFER).unlink(missing_ok=True)

    def _load(self, state: dict[str, Any]) -> None:
        """Restore the run from its checkpoint (read only: nothing is written here)."""
        self.learner.load_state_dict(state["learner"])
        counters = state["counters"]
        self.episodes, self.updates = int(counters["episodes"]), int(counters["updates"])
        self.update_credit, self.elapsed_before = float(counters["update_credit"]), float(counters["elapsed"])
        cpu = counters.get("cpu")  # absent from checkpoints written before it was counted
        self.cpu_before = None if cpu is None else float(cpu)
        self.peak_memory_before_mb = float(counters.get("peak_memory_mb", 0.0))
        self.frames = int(counters.get("frames", 0))  # checkpoints before format 2 have no frame count or timers
        self.timers.update(counters.get("timers", {}))
        # before the count existed every update stepped both groups
        self.gradient_steps.update(counters.get("gradient_steps", dict.fromkeys(self.gradient_steps, self.updates)))
        for key, values in state["recent"].items():
            self.recent[key].extend(values)
        self.first_success = dict(state["first_success"])
        self.best = dict(state["best"])
        torch.set_rng_state(state["rng"]["torch"])
        self.env.base_env.rng.set_state(state["rng"]["env"])
        if self.learner.on_policy:
            return
        name = state.get("buffer_file", LEGACY_BUFFER)
        buffer_path = self.run_dir / name if name else None
        if buffer_path is not None and buffer_path.exists():
            saved = load_checkpoint(buffer_path, map_location=self.cfg.device)
            if name != LEGACY_BUFFER and saved.get("episodes") != self.episodes:
                raise ValueError(f"{buffer_path} holds the buffer of episode {saved.get('episodes')}, "
                                 f"but {self.checkpoint_path} is at episode {self.episodes}; "
                                 "they do not belong together")
            self.buffer.load_state_dict(saved["buffer"])
        else:
            logging.getLogger(__name__).warning(
                "%s has no replay buffer (train.keep_buffer=false removed it): resuming with an empty replay buffer",
                self.run_dir)

    # ------------------------------------------------------------------ loop
    def elapsed(self) -> float:
        return self.elapsed_before + time.perf_counter() - self.start

    def cpu_time(self) -> float | None:
        """CPU seconds of this run's processes so far (the training process; collector workers not
        included): unlike the wall time, it does not grow when other jobs share the cores."""
        if self.cpu_before is None:
            return None
        return self.cpu_before + time.process_time() - self.cpu_start

    def peak_memory_mb(self) -> float:
        """The largest resident memory any of this run's training processes reached (resumed runs: over
        every process that trained it)."""
        return max(self.peak_memory_before_mb, peak_memory_mb())

    @contextlib.contextmanager
    def _timed(self, timer: str):
        """Adds the block's wall time to ``self.timers[timer]`` (logged as ``time/<timer>``)."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timers[timer] += time.perf_counter() - start

    def _log_counters(self) -> None:
        """Frames and timers beside the episode axis, so runs of other batch sizes compare."""
        self.logger.log_scalar("counters/total_frames", self.frames, step=self.episodes)
        for group, steps in self.gradient_steps.items():
            self.logger.log_scalar(f"counters/gradient_steps_{group}", steps, step=self.episodes)
        for key, value in self.timers.items():
            self.logger.log_scalar(f"time/{key}", value, step=self.episodes)

    def _log_episodes(self, batch: TensorDictBase) -> None:
        metrics = episode_metrics(batch)
        for row in range(batch.shape[0]):
            step = self.episodes + row
            for key, values in metrics.items():
                value = float(values[row])
                self.recent[key].append(value)
                self.logger.log_scalar(f"train/{key}", value, step=step)
        eps = getattr(self.learner.exploration, "eps", None)  # PPO's Gaussian has none (loss/policy_std instead)
        if eps is not None:
            self.logger.log_scalar("train/epsilon", float(eps), step=self.episodes)
        counts = shield_counts(batch, batch.get(MASK_KEY))  # the exploring policy's proposals it changed
        for key, value in ({} if counts is None else shield_share(*counts.values())).items():
            self.logger.log_scalar(f"train/{key}", value, step=self.episodes)

    def _evaluate(self) -> dict[str, float]:
        """Validation episodes; keeps the best actor so far (success rate, then reward)."""
        metrics = evaluate(self.val_env, self.learner.eval_policy, self.cfg.train.validation_seed,
                           self.cfg.env.max_steps)
        result = summarise(metrics)
        for key, value in result.items():
            self.logger.log_scalar(f"eval/{key}", value, step=self.episodes)
        self.logger.log_scalar("eval/wall_time_s", self.elapsed(), step=self.episodes)
        for level in self._success_levels():
            if level not in self.first_success and _reaches(result["success_rate"], float(level)):
                self.first_success[level] = self.elapsed()
        score = [result["success_rate"], result["episode_reward"]]
        if self.best["score"] is None or score > self.best["score"]:
            actor_state = {k: v.detach().clone() for k, v in self.learner.actor.state_dict().items()}
            self.best = {"score": score, "episode": self.episodes, "actor": actor_state}
        self.last_eval = result
        return result

    def _success_levels(self) -> list[str]:
        """The success rates whose first wall time the summary reports (``time_to_success_s``)."""
        levels = ["0.90", "0.95"]
        stop = self.cfg.train.stop_at_success
        if stop > 0 and f"{stop:.2f}" not in levels:
            levels.append(f"{stop:.2f}")
        return levels

    def _test(self) -> dict[str, Any]:
        """Held-back test episodes for the last actor and for the best validated one."""
        seed, horizon = self.cfg.train.eval_seed, self.cfg.env.max_steps
        last = summarise(evaluate(self.test_env, self.learner.eval_policy, seed, horizon))
        result = {"last": last, "best": last, "best_episode": self.episodes}
        if self.best["actor"] is not None and self.best["episode"] != self.episodes:
            current = {k: v.detach().clone() for k, v in self.learner.actor.state_dict().items()}
            self.learner.actor.load_state_dict(self.best["actor"])
            result["best"] = summarise(evaluate(self.test_env, self.learner.eval_policy, seed, horizon))
            result["best_episode"] = self.best["episode"]
            self.learner.actor.load_state_dict(current)
        for which in ("last", "best"):
            for key, value in result[which].items():
                self.logger.log_scalar(f"test_{which}/{key}", value, step=self.episodes)
        return result

    def _anneal_shield(self) -> None:
        """``train.shield_anneal_episodes``: the chance that the shield flies the next training episodes."""
        anneal = self.cfg.train.shield_anneal_episodes
        if anneal:
            self.collection_shield.fly_probability = max(0.0, 1.0 - self.episodes / anneal)
            self.logger.log_scalar("train/shield_fly_probability", self.collection_shield.fly_probability,
                                   step=self.episodes)

    def _updates_for(self, new_episodes: int) -> int:
        if len(self.buffer) < max(self.cfg.train.warmup_episodes, 1):
            return 0
        self.update_credit += new_episodes * self.cfg.algo.updates_per_episode
        count = int(self.update_credit)
        self.update_credit -= count
        return count

    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        self.start, self.cpu_start = time.perf_counter(), time.process_time()
        self._anneal_shield()  # a resumed run continues the schedule where it stopped
        collector = make_collector(cfg, self.env, self.learner)
        bar = tqdm(total=cfg.train.episodes, initial=self.episodes, disable=not cfg.train.progress, unit="ep",
                   dynamic_ncols=True)
        next_eval = (self.episodes // cfg.train.eval_every + 1) * cfg.train.eval_every
        next_ckpt = (self.episodes // cfg.train.checkpoint_every + 1) * cfg.train.checkpoint_every
        info: dict[str, float] = {}
        try:
            # a run killed after its last checkpoint but before its summary only needs the test
            batches = iter(collector if self.episodes < cfg.train.episodes else ())
            while True:
                with self._timed("collection_s"):
                    batch = next(batches, None)
                if batch is None:
                    break
                if self.episodes + batch.shape[0] > cfg.train.episodes:
                    # the last batch keeps only the episodes the budget asks for (the run is exactly
                    # train.episodes long even when that is no multiple of train.num_envs)
                    batch = batch[: cfg.train.episodes - self.episodes]
                k = batch.shape[0]
                self._log_episodes(batch)
                self.episodes += k
                self._anneal_shield()
                self.frames += int(batch.get(MASK_KEY).sum())
                self.learner.exploration.step(k)
                with self._timed("update_s"):
                    if self.learner.on_policy:  # COMA, MAPPO, IPPO: each fresh batch right away, no replay buffer
                        info, steps = self.learner.update_on_policy(batch)
                    else:
                        if cfg.train.shield_penalty or self.shield_imitation:
                            shield_feedback(batch, cfg.train.shield_penalty, keep_target=bool(self.shield_imitation))
                        if self.shaping is not None:
                            self.shaping(batch)
                        self.buffer.extend(batch)
                        step_info, steps = self.learner.update_off_policy(
                            self.buffer.sample, self._updates_for(k), self.gradient_steps["critic"])
                        info = step_info or info  # no step this batch: the last step's info is logged again
                    self.updates += steps["critic"]
                    for group, count in steps.items():
                        self.gradient_steps[group] += count
                    collector.update_policy_weights_()
                if info:
                    for key, value in info.items():
                        self.logger.log_scalar(f"loss/{key}", value, step=self.episodes)
                self._log_counters()
                bar.update(k)
                eps = getattr(self.learner.exploration, "eps", None)
                bar.set_postfix(reward=f"{_mean(self.recent['episode_reward']):.2f}",
                                success=f"{_mean(self.recent['success']):.2f}",
                                **({} if eps is None else {"eps": f"{float(eps):.2f}"}))
                finished = self.episodes >= cfg.train.episodes or (
                    cfg.train.time_budget_s > 0 and self.elapsed() >= cfg.train.time_budget_s)
                if self.episodes >= next_eval or finished:
                    with self._timed("evaluation_s"):
                        result = self._evaluate()
                    next_eval += cfg.train.eval_every
                    if cfg.train.stop_at_success > 0 and _reaches(result["success_rate"], cfg.train.stop_at_success):
                        self.stopped_at_success = float(cfg.train.stop_at_success)
                        finished = True
                if self.episodes >= next_ckpt or finished:
                    self._save()
                    next_ckpt += cfg.train.checkpoint_every
                if finished:
                    break
        finally:
            collector.shutdown()
            bar.close()
        with self._timed("evaluation_s"):
            test = self._test()
        summary = self._summary(test)
        self._log_final_hparams(summary)
        if not cfg.train.keep_buffer:  # after the summary: a kill before it leaves a resumable run
            self.folder.remove_stale(keep=None)
        return summary

    def _summary(self, test: dict[str, Any]) -> dict[str, Any]:
        rewards = list(self.recent["episode_reward"])
        summary = {
            "algo": self.cfg.algo.name, "env": self.cfg.env.name, "reward": self.cfg.reward, "seed": self.cfg.seed,
            "episodes": self.episodes, "updates": self.updates, "gradient_steps": dict(self.gradient_steps),
            "wall_time_s": self.elapsed(), "cpu_time_s": self.cpu_time(), "peak_memory_mb": self.peak_memory_mb(),
            "train_last100_reward_mean": _mean(rewards), "train_last100_reward_std": _std(rewards),
            "train_last100_success": _mean(self.recent["success"]),
            "eval": test["best"], "eval_last": test["last"], "eval_best_episode": test["best_episode"],
            "validation_last": self.last_eval, "time_to_success_s": self.first_success,
            "total_frames": self.frames, "time_s": dict(self.timers),
            **({} if self.stopped_at_success is None else {"stopped_at_success": self.stopped_at_success}),
            "checkpoint": str(self.checkpoint_path),
            "logs": str(self.run_dir / self.cfg.logger), "tensorboard": str(self.run_dir / "tensorboard"),
        }
        save_json(self.run_dir / SUMMARY, summary)
        return summary

    def _log_final_hparams(self, summary: dict[str, Any]) -> None:
        """The settings with the final test metrics, one HParams session per finished budget
        (``tensorboard/hparams-<episodes>``); the CSV logger got the settings at the start."""
        if self.cfg.logger != "tensorboard":
            return
        metrics = {}
        for tag, (key, sub) in HPARAM_METRICS.items():
            value = summary.get(key)
            value = value.get(sub) if isinstance(value, dict) else value
            if isinstance(value, (int, float)) and math.isfinite(value):
                metrics[tag] = float(value)
        self.logger.experiment.add_hparams(flat_hparams(self.cfg), metrics, run_name=f"hparams-{self.episodes}")


def _reaches(rate: float, level: float) -> bool:
    """Rates are float32 means (95/100 reads 0.9499999...): compare with a tolerance."""
    return rate >= level - 1e-6


def _mean(values) -> float:
    values = list(values)
    return sum(values) / len(values) if values else float("nan")


def _std(values) -> float:
    values = list(values)
    if len(values) < 2:
        return float("nan")
    mean = _mean(values)
    return math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))


def finished_summary(cfg: DictConfig) -> dict[str, Any] | None:
    """The summary of a run folder that already completed this budget with this config, else ``None``.

    Rerunning a sweep then skips finished runs instead of failing on their checkpoints;
    a folder holding another config raises :class:`ConfigError` naming the keys that differ.
    """
    return RunFolder(cfg.run_dir, overwrite=cfg.train.overwrite).finished(cfg)


def prepare(cfg: DictConfig) -> Trainer | dict[str, Any]:
    """Validate and build one training job, or the summary of the finished run it repeats.

    Nothing is written to the run folder unless every check passed.
    """
    validate(cfg)
    folder = RunFolder(cfg.run_dir, overwrite=cfg.train.overwrite)
    done = folder.check(cfg)
    return done if done is not None else Trainer(cfg, folder)


def train(cfg: DictConfig) -> dict[str, Any]:
    """Validate, build and run one training job (or return a finished one's summary)."""
    job = prepare(cfg)
    return job if isinstance(job, dict) else job.run()


@hydra.main(version_base="1.3", config_path="pkg://code_torchrl.conf", config_name="config")
def app(cfg: DictConfig) -> dict[str, Any]:
    """The Hydra application: validate, build, train, report."""
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    try:
        trainer = prepare(cfg)
    except (ConfigError, ValueError, FileNotFoundError, RuntimeError, OSError) as err:
        remove_if_empty(cfg.run_dir, stop=Path.cwd())  # Hydra made the folder before validation
        print(f"code-train: error: {err}", file=sys.stderr)
        sys.exit(2)
    if isinstance(trainer, dict):
        print(f"code-train: {cfg.run_dir} already finished {trainer['episodes']} episodes; skipped "
              "(train.overwrite=true runs it again)")
        return trainer
    summary = trainer.run()
    ev = summary["eval"]
    print(
        f"code-train: {summary['algo']} on {summary['env']}/r_{summary['reward']} seed {summary['seed']}: "
        f"{summary['episodes']} episodes in {summary['wall_time_s']:.0f} s; last-100 training reward "
        f"{summary['train_last100_reward_mean']:.2f} ± {summary['train_last100_reward_std']:.2f}; "
        f"test success {ev.get('success_rate', float('nan')):.2%}, "
        f"collisions {ev.get('collision_rate', float('nan')):.2%} "
        f"(actor chosen on validation seeds at episode {summary['eval_best_episode']}; last actor: "
        f"{summary['eval_last'].get('success_rate', float('nan')):.2%} success)\n"
        + (f"  TensorBoard: tensorboard --logdir {summary['tensorboard']}\n" if cfg.logger == "tensorboard"
           else f"  CSV logs:    {summary['logs']}/scalars\n")
        + f"  checkpoint:  {summary['checkpoint']}\n"
        f"  summary:     {Path(trainer.run_dir) / SUMMARY}"
    )
    return summary


def main() -> None:
    """``code-train``: :func:`app` with Hydra's composition errors (an unknown key, say) in one line.

    Hydra reports composition errors itself, over several lines, unless ``HYDRA_FULL_ERROR``
    is set; then they reach this function. A user who sets it gets Hydra's full report.
    """
    if os.environ.get("HYDRA_FULL_ERROR"):
        app()
        return
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        app()
    except ConfigCompositionException as err:
        print(f"code-train: error: {composition_error(err)}", file=sys.stderr)
        sys.exit(2)
    finally:
        del os.environ["HYDRA_FULL_ERROR"]


if __name__ == "__main__":
    main()
