"""How far does the trained critic move when one UAV's action is masked out, and what does that do to the advantage?

    python bench/masked_shift.py runs/2u1o-ave/code/seed0/checkpoint.pt --steps 2000

CoDe's counterfactual baseline evaluates the centralised critic with one other agent's
action masked (action 0, mask bit 0). A critic trained only on full joint actions
(``algo.mask_dropout=0``) has never seen such an input. For a checkpoint of a
centralised-critic learner (CoDe, Naive Default, MADDPG) this reports, per UAV ``j``, the
mean ``|Q(all on) - Q(a_j masked)|`` (member 0 of twin critics), and per UAV ``i`` the
standard deviation over the steps of the advantage ``A_i = Q - b_i`` under the
counterfactual and under the default-action baseline
(:func:`code_torchrl.losses.masked_shift`).

The steps are ``--steps`` transitions drawn (``--seed``) from the replay buffer saved with
the checkpoint, the distribution the critic was trained on; without one (``train.keep_buffer
=false`` deleted it), from a rollout of the checkpoint's exploring policy at its saved
epsilon, the closest stand-in for the latest episodes of the buffer.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from code_torchrl.buffer import MASK_KEY, load_replay_buffer
from code_torchrl.checkpoint import load_checkpoint
from code_torchrl.environment import make_env
from code_torchrl.losses import BASELINES, MADDPGLoss, MaskedShift, masked_shift
from code_torchrl.trained_actor import load_learner

ALGOS = ("code", "naive_default", "maddpg")  # the learners whose critic takes mask bits


def _buffer_steps(path: Path, loss: MADDPGLoss, cfg) -> TensorDictBase | None:
    """The valid transitions ``[M]`` of the replay buffer saved at ``path`` (``None`` if empty)."""
    buffer = load_replay_buffer(load_checkpoint(path)["buffer"], cfg.env.max_steps, loss.in_keys,
                                cfg.algo.buffer_episodes)
    if not len(buffer):
        return None
    rows = buffer.episodes()
    return rows[rows.get(MASK_KEY)]


def _rollout_steps(learner, cfg, steps: int, seed: int) -> TensorDictBase:
    """``steps`` transitions of the exploring policy, as flat one-step episodes (episodes that end
    are reset in place; the critic needs no history)."""
    horizon = int(cfg.env.max_steps)
    env = make_env(cfg, math.ceil(steps / horizon), seed, learner.actor)
    env.set_seed(seed)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(horizon, learner.policy, break_when_any_done=False, auto_reset=True)
    return rollout.reshape(-1)


def measure(checkpoint: str, steps: int, seed: int, num_samples: int | None = None,
            rollout: bool = False) -> tuple[MaskedShift, str]:
    """:class:`MaskedShift` of a checkpoint's critic on ``steps`` transitions, and where they came from.

    ``num_samples``: the counterfactual baseline's ``K`` (default: the run's ``algo.num_samples``,
    10 for MADDPG, which has none); ``rollout``: the exploring policy's transitions even when the
    run kept its replay buffer (to compare a run that kept one with one that did not)."""
    learner, cfg, state = load_learner(checkpoint)
    if cfg.algo.name not in ALGOS:
        raise ValueError(f"algo {cfg.algo.name!r} has no mask-aware central critic Q(s, o, a); "
                         f"allowed: {' | '.join(ALGOS)}")
    num_samples = num_samples or int(getattr(cfg.algo, "num_samples", 10))
    loss = learner.loss
    name = state.get("buffer_file")
    path = Path(checkpoint).parent / name if name else None
    data = _buffer_steps(path, loss, cfg) if not rollout and path is not None and path.is_file() else None
    with torch.random.fork_rng(devices=[]):  # the exploration noise and the baseline's draws, repeatable per seed
        torch.manual_seed(seed)
        if data is not None:
            source = f"replay buffer {path.name}"
        else:
            data = _rollout_steps(learner, cfg, steps, seed)
            source = f"rollout of the exploring policy (epsilon {float(learner.exploration.eps):.3f})"
        pick = torch.randperm(data.shape[0])[:steps].sort().values
        return masked_shift(loss, data[pick].select(*loss.in_keys, strict=False), num_samples=num_samples), source


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--steps", type=int, default=2000, help="transitions evaluated")
    parser.add_argument("--seed", type=int, default=0, help="which transitions, the rollout and the baseline's draws")
    parser.add_argument("--samples", type=int, default=None,
                        help="uniform actions per coalition of the counterfactual baseline "
                             "(default: the run's algo.num_samples, else 10)")
    parser.add_argument("--rollout", action="store_true",
                        help="the exploring policy's transitions even when the run kept its buffer")
    args = parser.parse_args(argv)
    if args.steps < 1 or (args.samples is not None and args.samples < 1):
        sys.exit(f"masked_shift: --steps={args.steps} and --samples={args.samples} must be >= 1")
    torch.set_num_threads(1)
    try:
        report, source = measure(args.checkpoint, args.steps, args.seed, args.samples, args.rollout)
    except (FileNotFoundError, ValueError) as err:
        sys.exit(f"masked_shift: {err}")
    print(f"{args.checkpoint}: {report.steps} transitions from the {source}; critic member 0, "
          f"Q mean {report.q_mean:+.2f}, std {report.q_std:.2f}; counterfactual baseline with K = {report.num_samples}")
    print("| UAV | mean abs(Q - Q(its action masked)) | mean (Q(masked) - Q) | "
          + " | ".join(f"std A, {kind}" for kind in BASELINES) + " |")
    print("|---|---|---|" + "---|" * len(BASELINES))
    for j in range(len(report.shift)):
        stds = " | ".join(f"{report.advantage_std[kind][j]:.3f}" for kind in BASELINES)
        print(f"| {j} | {report.shift[j]:.3f} | {report.shift_mean[j]:+.3f} | {stds} |")


if __name__ == "__main__":
    main()
