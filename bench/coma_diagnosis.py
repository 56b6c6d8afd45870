"""Why a COMA checkpoint flies straight: its actor's policy and its critic's per-bin Q.

    python bench/coma_diagnosis.py runs/comparison/2u1o-ave/coma/seed0-<hash>/checkpoint.pt --episodes 128

Collects one seeded batch of ``--episodes`` episodes with the checkpoint's own training policy
(bins sampled from the ``eps``-mixed softmax at the checkpoint's ``eps``, through the training
collector) and evaluates, on every valid step of it, what COMA's update sees there:

* the actor (its softmax, without ``eps``): mean entropy (``log U`` is uniform, 0 is one bin),
  mean probability of the straight-ahead bin, the share of agent-steps whose greedy bin is
  straight, and the spread of its logits across states (the standard deviation over states of
  each bin's logit, centred on the state's mean logit, averaged over bins and agents) - near 0
  when the policy is the same everywhere;
* the critic: ``Q_i(s, u_-i, .)`` at the others' taken bins, centred on its own mean over the
  bins; its mean over states is the bin profile shared by all states, which the counterfactual
  advantage passes to the shared actor as a preference for some bin everywhere. ``shared`` is
  the mean size of that profile, ``varying`` the mean standard deviation over states around it
  (the part that could tell the actor *when* to turn);
* on the last ``--lookback`` steps of the episodes that ended in a collision: the critic's Q of
  its best turning bin minus its Q of straight ahead (positive: it knows a turn is better there).

``--profile-drift EPISODES`` (trains, in a temporary folder) asks how much of that shared profile is
noise: it trains COMA with the checkpoint's config under a uniform random actor (``eps = 1``
throughout, so neither acting, the baseline nor the critic's targets depend on the actor) for
``EPISODES`` episodes, once per ``algo.critic_own_action`` (``heads``, ``input``), and measures the
state-averaged profile above, on the same seeded batch, after ``EPISODES // 2`` and after
``EPISODES`` episodes: ``drift`` is the mean absolute change per bin between the two, ``jagged``
the mean absolute difference of neighbouring bins at the end. Under a uniform actor the true
profile (the return of each bin against the average one) is fixed, so what moves is fitting noise.
"""
from __future__ import annotations

import argparse
import copy
import math
import sys
import tempfile
from pathlib import Path

import torch

from code_torchrl.environment import make_env
from code_torchrl.models import COMA_OWN_ACTIONS
from code_torchrl.train import make_collector, train
from code_torchrl.trained_actor import load_learner


def require_coma(cfg) -> None:
    """A one-line ``ValueError`` unless the checkpoint is COMA's (a categorical actor over bins, a per-bin critic)."""
    if cfg.algo.name != "coma":
        raise ValueError(f"algo {cfg.algo.name!r} is not COMA; allowed: coma")


def _collect(learner, cfg, episodes: int, seed: int):
    """One batch of ``episodes`` whole episodes from the training collector (the training policy)."""
    cfg.train.num_envs = episodes
    cfg.train.collector_workers = 0
    env = make_env(cfg, episodes, seed, learner.actor)
    collector = make_collector(cfg, env, learner)
    try:
        return next(iter(collector))
    finally:
        collector.shutdown()


def diagnosis(checkpoint: str, episodes: int, seed: int, lookback: int) -> dict:
    """The actor's and the critic's numbers of the module docstring, on one seeded batch."""
    learner, cfg, _ = load_learner(checkpoint)
    require_coma(cfg)
    torch.manual_seed(seed)  # the collector samples the bins from torch's global generator
    batch = _collect(learner, cfg, episodes, seed)
    loss = learner.loss
    k = loss.tensor_keys
    b = loss.checked_batch(batch)
    E, T = b.mask.shape
    with torch.no_grad():
        logits = loss.actor_outputs(b, k.logits)[:, :-1][b.mask]  # [N, n, U]
        n, U = logits.shape[-2:]
        index = batch.get(k.action_index)[b.mask].reshape(-1, n).long()
        cb = b.compact()
        q = loss.bin_values(loss.value_network_params, cb.state, cb.joint_observation(), index)  # [N, n, U]
    straight = U // 2  # heading_bins: an odd count has 0 in the middle
    p = torch.softmax(logits, -1)
    entropy = -(p * torch.log_softmax(logits, -1)).sum(-1)
    centred_logits = logits - logits.mean(-1, keepdim=True)
    qc = q - q.mean(-1, keepdim=True)
    profile = qc.mean(0)  # [n, U]

    length = b.mask.sum(1)  # steps per episode
    collided = batch["next", "metrics", "collision"].reshape(E, T, -1)[torch.arange(E), length - 1].any(-1)
    step = torch.arange(T).expand(E, T)[b.mask]
    episode = torch.arange(E).unsqueeze(1).expand(E, T)[b.mask]
    to_go = length[episode] - 1 - step
    turns = torch.cat([q[..., :straight], q[..., straight + 1:]], -1)
    gap = turns.max(-1).values - q[..., straight]  # [N, n]
    pre = []
    for kk in range(lookback):
        pick = collided[episode] & (to_go == kk)
        pre.append({"k": kk, "count": int(pick.sum()),
                    "turn_minus_straight": float(gap[pick].mean()) if pick.any() else float("nan")})
    return {
        "episodes": E, "states": int(b.mask.sum()), "collided": int(collided.sum()),
        "eps": float(learner.exploration.eps), "n_bins": U, "straight_bin": straight,
        "entropy": float(entropy.mean()), "max_entropy": math.log(U),
        "p_straight": float(p[..., straight].mean()),
        "greedy_straight": float((logits.argmax(-1) == straight).float().mean()),
        "logit_spread": float(centred_logits.std(0).mean()),
        "q_profile": profile.mean(0).tolist(),  # over agents too: one profile [U]
        "shared": float(profile.abs().mean()), "varying": float(qc.std(0).mean()),
        "pre_collision": pre,
    }


def profile_drift(checkpoint: str, episodes: int, seed: int, train_episodes: int) -> dict[str, dict]:
    """Per ``critic_own_action``: the profile after half and after all ``train_episodes`` of a
    uniform-actor run from scratch, its drift between the two and its jaggedness at the end."""
    _, base, _ = load_learner(checkpoint)
    require_coma(base)
    out = {}
    for own in COMA_OWN_ACTIONS:
        with tempfile.TemporaryDirectory(prefix="coma_drift_") as folder:
            cfg = copy.deepcopy(base)
            cfg.run_dir = folder
            cfg.algo.critic_own_action = own
            cfg.exploration.eps_start = cfg.exploration.eps_end = 1.0
            cfg.train.update(resume=False, overwrite=False, progress=False, collector_workers=0, init_from="",
                             eval_every=train_episodes, checkpoint_every=train_episodes, eval_episodes=8)
            profiles = []
            for length in (train_episodes // 2, train_episodes):
                cfg.train.episodes = length
                train(cfg)
                cfg.train.resume = True  # the second half continues the first
                profiles.append(
                    torch.tensor(diagnosis(str(Path(folder) / "checkpoint.pt"), episodes, seed, 1)["q_profile"]))
        half, end = profiles
        out[own] = {"half": half.tolist(), "end": end.tolist(), "drift": float((end - half).abs().mean()),
                    "jagged": float((end[1:] - end[:-1]).abs().mean())}
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=128)
    parser.add_argument("--seed", type=int, default=2_000_003,
                        help="episode seed (default: training's validation seed)")
    parser.add_argument("--lookback", type=int, default=4, help="steps before a collision that are reported")
    parser.add_argument("--profile-drift", type=int, default=0, metavar="EPISODES",
                        help="also train the critic under a uniform actor for EPISODES episodes (default 0: off)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.lookback < 1:
        sys.exit(f"coma_diagnosis: --episodes={args.episodes} and --lookback={args.lookback} must be >= 1")
    if args.profile_drift != 0 and args.profile_drift < 2:
        sys.exit(f"coma_diagnosis: --profile-drift={args.profile_drift} is invalid; expected 0 (off) or an int >= 2")
    torch.set_num_threads(1)
    try:
        r = diagnosis(args.checkpoint, args.episodes, args.seed, args.lookback)
    except (FileNotFoundError, ValueError) as err:
        sys.exit(f"coma_diagnosis: {err}")
    print(f"{args.checkpoint}: {r['episodes']} episodes ({r['collided']} collided), {r['states']} states, "
          f"training policy at eps={r['eps']:.3f}")
    print(f"actor: entropy {r['entropy']:.3f} (uniform {r['max_entropy']:.3f}), p(straight) {r['p_straight']:.3f}, "
          f"greedy bin straight {r['greedy_straight']:.3f}, logit spread over states {r['logit_spread']:.3f}")
    print("critic: per-bin Q minus its mean over bins, averaged over states (straight = bin "
          f"{r['straight_bin']}): " + " ".join(f"{v:+.2f}" for v in r["q_profile"]))
    print(f"critic: shared by all states {r['shared']:.3f}, varying with the state {r['varying']:.3f}")
    print("| steps before the collision | states | Q(best turn) - Q(straight) |")
    print("|---|---|---|")
    for row in r["pre_collision"]:
        if row["count"]:
            print(f"| {row['k']} | {row['count']} | {row['turn_minus_straight']:+.2f} |")
    if args.profile_drift:
        try:
            drift = profile_drift(args.checkpoint, args.episodes, args.seed, args.profile_drift)
        except (FileNotFoundError, ValueError) as err:
            sys.exit(f"coma_diagnosis: {err}")
        half = args.profile_drift // 2
        print(f"\nUniform actor, critic trained from scratch: the state-averaged profile after {half} and "
              f"{args.profile_drift} episodes")
        print("| critic_own_action | profile after the first half | profile at the end | drift | jagged |")
        print("|---|---|---|---|---|")
        for own, row in drift.items():
            fmt = lambda v: " ".join(f"{x:+.2f}" for x in v)  # noqa: E731
            print(f"| {own} | {fmt(row['half'])} | {fmt(row['end'])} | {row['drift']:.3f} | {row['jagged']:.3f} |")


if __name__ == "__main__":
    main()
