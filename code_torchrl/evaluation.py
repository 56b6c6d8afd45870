"""Deterministic evaluation on fixed, held-back seeds.

One batched environment with one row per evaluation episode is seeded once and rolled
out with the policy in deterministic mode; each row's metrics are read at its first
``done``. The same seed always gives the same episodes, so policies are compared on
identical scenarios.
"""
from __future__ import annotations

import math
import time
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from code_torchrl.environment import base_env
from code_torchrl.envs.physics import swept_distance
from code_torchrl.models import SHIELD_KEYS

#: per-episode counts of a policy flown through the one-step shield (``shield_counts``)
SHIELD_COUNTS = ("shield_changed", "shield_decisions", "shield_correction")


def first_done(rollout: TensorDictBase) -> torch.Tensor:
    """``[B]``: the step at which each row of a ``[B, T]`` rollout first finished."""
    done = rollout.get(("next", "done")).squeeze(-1)  # [B, T]
    if not bool(done.any(-1).all()):
        raise RuntimeError("evaluation rollout ended before every episode finished; raise max_steps")
    return done.float().argmax(-1)  # index of the first True


def first_done_metrics(rollout: TensorDictBase, first: torch.Tensor | None = None) -> TensorDictBase:
    """Metrics ``[B]`` of each row's first finished episode in a ``[B, T]`` rollout (``first``: its
    :func:`first_done`, if already known)."""
    first = first_done(rollout) if first is None else first
    rows = torch.arange(first.shape[0], device=first.device)
    return rollout.get("next").get("metrics")[rows, first]


def shield_counts(steps: TensorDictBase, valid: torch.Tensor) -> dict[str, torch.Tensor] | None:
    """What the shield did in ``steps`` (a policy's outputs, ``[B, ...]``) where ``valid`` (``[B, ...]``,
    the leading dimensions of ``steps``): per row ``[B]``, the UAV decisions it changed, the decisions
    made (UAVs not yet arrived) and the summed size of its changes (``|executed - proposed|``, in units
    of the maximum turn); ``None`` when no shield acted."""
    changed = steps.get(SHIELD_KEYS["changed"], None)
    if changed is None:
        return None
    keep = valid.reshape(*valid.shape, *(1,) * (changed.ndim - valid.ndim)).to(torch.float64)
    size = (steps.get(("agents", "action")) - steps.get(SHIELD_KEYS["proposed"])).abs() * changed
    parts = (changed, steps.get(SHIELD_KEYS["deciding"]), size)
    return {key: (part.to(torch.float64) * keep).flatten(1).sum(1) for key, part in zip(SHIELD_COUNTS, parts)}


def shield_share(changed: torch.Tensor, decisions: torch.Tensor, correction: torch.Tensor) -> dict[str, float]:
    """The share of UAV decisions the shield changed and the mean size of a change, from summed counts."""
    n_changed = float(changed.sum())
    return {"shield_share": n_changed / max(float(decisions.sum()), 1.0),
            "shield_change": float(correction.sum()) / n_changed if n_changed else 0.0}


@torch.no_grad()
def evaluate(env: EnvBase, policy: Callable[[TensorDictBase], TensorDictBase], seed: int,
             max_steps: int) -> TensorDictBase:
    """Per-episode metrics of ``policy`` on ``env.batch_size[0]`` seeded episodes (with
    :data:`SHIELD_COUNTS` over each first episode when the policy flies through the shield)."""
    env.set_seed(seed)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(max_steps, policy, break_when_any_done=False, auto_reset=True)
    first = first_done(rollout)
    metrics = first_done_metrics(rollout, first)
    counts = shield_counts(rollout, torch.arange(rollout.shape[1], device=first.device) <= first.unsqueeze(-1))
    for key, value in (counts or {}).items():
        metrics.set(key, value)
    return metrics


def summarise(metrics: TensorDictBase) -> dict[str, float]:
    """Scalar summary (rates and means) of per-episode metrics (and the shield's share, if it flew)."""
    collision = metrics["collision"].float()
    shield = shield_share(*(metrics[key] for key in SHIELD_COUNTS)) if SHIELD_COUNTS[0] in metrics.keys() else {}
    return {
        **shield,
        "success_rate": metrics["success"].float().mean().item(),
        "collision_rate": collision.mean().item(),
        "episode_reward": metrics["episode_reward"].mean().item(),
        "energy": metrics["energy"].sum(-1).mean().item(),
        "min_dist_u2o": metrics["min_dist_u2o"].mean().item(),
        "min_dist_u2u": metrics["min_dist_u2u"].mean().item(),
        "steps": metrics["steps"].float().mean().item(),
    }


# ---------------------------------------------------------------------- Table 2 loop
def _pair_min_distances(env, before_uav: torch.Tensor, before_obs: torch.Tensor,
                        active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row minimum swept UAV–obstacle and UAV–UAV distance over the step just taken, ``[B]`` each.

    Recomputed from the environment's positions before and after the step (the same
    swept-segment geometry as the environment's collision check); pairs with a UAV that
    had already arrived are left out, as in the environment.
    """
    dt = env.dt
    v_u = (env.uav_pos - before_uav) / dt
    v_o = (env.obs_pos - before_obs) / dt
    inf = torch.tensor(float("inf"), device=before_uav.device)
    B, n = active.shape
    if env.n_obstacles:
        d_uo = swept_distance(before_uav[:, :, None], v_u[:, :, None], before_obs[:, None], v_o[:, None], dt)
        d_uo = torch.where(active[:, :, None], d_uo, inf).flatten(1).amin(1)
    else:
        d_uo = torch.full((B,), float("inf"), device=before_uav.device)
    if n > 1:
        d_uu = swept_distance(before_uav[:, :, None], v_u[:, :, None], before_uav[:, None], v_u[:, None], dt)
        ok = active[:, :, None] & active[:, None, :] & ~torch.eye(n, dtype=torch.bool, device=active.device)
        d_uu = torch.where(ok, d_uu, inf).flatten(1).amin(1)
    else:
        d_uu = torch.full((B,), float("inf"), device=before_uav.device)
    return d_uo, d_uu


@torch.no_grad()
def run_episodes(env: EnvBase, policy, seed: int, max_steps: int, *, progress=None) -> dict[str, torch.Tensor]:
    """Roll ``policy`` out on ``env.batch_size[0]`` seeded episodes, timing every policy call.

    Like :func:`evaluate` (same seed → same first episodes, metrics of each row's first
    ``done``) but with an explicit loop so that (a) only the policy call is timed
    (``time.perf_counter`` around ``policy(td)``), (b) per-step swept distances are
    recorded from the environment so the minimum distances *before* a collision can be
    reported, and (c) the loop stops as soon as every row has finished once. Rows that
    have finished keep being stepped (their results are frozen) until all are done.

    Returns a dict of tensors: the environment's metrics at the first ``done`` (``[E]`` or
    ``[E, n]``), ``arrived`` ``[E, n]`` (the UAVs at their final target then),
    ``min_dist_u2o_safe``/``min_dist_u2u_safe`` ``[E]`` (minimum over the
    steps before the colliding step; over all steps for episodes without a collision),
    ``call_s`` ``[T]`` (seconds per policy call), ``decisions`` ``[T]`` (UAV decisions
    produced by each call = envs × UAVs), ``planned`` ``[T]`` (decisions that needed
    planning, from ``policy.last_planned`` when the policy reports it) and, for a policy
    flown through the shield, :data:`SHIELD_COUNTS` ``[E]`` over each first episode.
    """
    base = base_env(env)
    env.set_seed(seed)
    td = env.reset()
    if hasattr(policy, "bind") and getattr(policy, "needs_env", False):
        policy.bind(base)
    B, n = base.batch_size[0], base.n_uavs
    dev = base.device
    finished = torch.zeros(B, dtype=torch.bool, device=dev)
    safe_uo = torch.full((B,), float("inf"), device=dev)
    safe_uu = torch.full((B,), float("inf"), device=dev)
    final = None
    arrived = torch.zeros(B, n, dtype=torch.bool, device=dev)
    calls, decisions, planned = [], [], []
    shield = None  # per-row counts of the shield's changes (SHIELD_COUNTS) when the policy flies through it
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(max_steps):
            t0 = time.perf_counter()
            td = policy(td)
            calls.append(time.perf_counter() - t0)
            counts = shield_counts(td, ~finished)
            if counts is not None:
                shield = counts if shield is None else {key: shield[key] + counts[key] for key in counts}
            decisions.append(B * n)
            planned.append(int(getattr(policy, "last_planned", B * n)))
            before_u, before_o, active = base.uav_pos.clone(), base.obs_pos.clone(), ~base.arrived
            td = env.step(td)
            d_uo, d_uu = _pair_min_distances(base, before_u, before_o, active)
            nxt = td.get("next")
            done = nxt.get("done").reshape(B)
            collided = nxt.get(("metrics", "collision")).reshape(B)
            new = done & ~finished
            count = ~finished & ~(new & collided)  # steps before the colliding one
            safe_uo = torch.where(count, torch.minimum(safe_uo, d_uo), safe_uo)
            safe_uu = torch.where(count, torch.minimum(safe_uu, d_uu), safe_uu)
            metrics = nxt.get("metrics")
            if final is None:
                final = metrics.clone()
            elif bool(new.any()):
                final[new] = metrics[new]
            arrived = torch.where(new[:, None], base.arrived, arrived)
            finished = finished | done
            if progress is not None:
                progress.update(1)
            td = step_mdp(td)
            if bool(finished.all()):
                break
    if not bool(finished.all()):
        raise RuntimeError("evaluation ended before every episode finished; raise max_steps")
    out = {key: final[key] for key in final.keys()}
    out["arrived"] = arrived
    no_pair = math.hypot(*base.arena)
    out["min_dist_u2o_safe"] = torch.where(torch.isfinite(safe_uo), safe_uo, torch.full_like(safe_uo, no_pair))
    out["min_dist_u2u_safe"] = torch.where(torch.isfinite(safe_uu), safe_uu, torch.full_like(safe_uu, no_pair))
    out["call_s"] = torch.tensor(calls, dtype=torch.float64)
    out["decisions"] = torch.tensor(decisions, dtype=torch.float64)
    out["planned"] = torch.tensor(planned, dtype=torch.float64)
    out.update(shield or {})
    return out
