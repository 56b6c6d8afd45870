"""How far a centralised critic's answers move when an agent's action is masked out.

CoDe's counterfactual baseline asks the critic ``Q(s, o, a)`` about joint actions with one
other agent masked (action 0, mask bit 0). A critic trained only with every bit on has never
seen such an input, and whatever it answers there enters every advantage. :func:`masked_shift`
measures, on a batch, how much masking each agent moves ``Q`` and how widely the advantage
``A_i = Q - b_i`` spreads under the counterfactual and under the default-action baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from .code import BASELINES, critic_baseline
from .maddpg import MADDPGLoss
from .ops import ActionSampler, mask_agent_actions, uniform_action_sampler

__all__ = ["MaskedShift", "masked_shift"]


@dataclass
class MaskedShift:
    """Per-agent statistics over the ``steps`` valid steps of a batch (lists of ``n`` floats)."""

    steps: int
    #: uniform actions per coalition of the counterfactual baseline
    num_samples: int
    q_mean: float
    q_std: float
    #: ``mean |Q(all on) - Q(a_j masked)|`` for each masked agent ``j``
    shift: list[float]
    #: ``mean (Q(a_j masked) - Q(all on))``: the sign of the shift
    shift_mean: list[float]
    #: baseline name -> std over the batch of ``A_i = Q(all on) - b_i`` for each agent ``i``
    advantage_std: dict[str, list[float]]
    #: baseline name -> mean of ``A_i``
    advantage_mean: dict[str, list[float]]


def masked_shift(
    loss: MADDPGLoss,
    tensordict: TensorDictBase,
    *,
    num_samples: int = 10,
    action_sampler: ActionSampler | None = None,
) -> MaskedShift:
    """:class:`MaskedShift` of ``loss``'s online critic (member 0 of an ensemble) on a batch.

    ``tensordict``: what the loss trains on (padded episodes ``[E, T]`` or flat transitions
    ``[B]``); only the valid steps count. The counterfactual baseline draws ``num_samples``
    actions per coalition from ``action_sampler`` (default: uniform on the loss's action box).
    Works for any :class:`MADDPGLoss`: CoDe's critic and MADDPG's take the same mask bits.
    """
    if not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"num_samples={num_samples!r} is invalid; allowed: an int >= 1")
    batch = loss.checked_batch(tensordict, scalar_actions=False).compact()
    action, vector = batch.action, batch.vector_actions
    obs_j = batch.joint_observation()
    N, n = action.shape[:2]
    comp = action.shape[2:]
    sampler = action_sampler or uniform_action_sampler(loss.action_low, loss.action_high)
    params = loss._cached_detached_value_params
    with torch.no_grad():
        q = loss._critic(params, batch.state, obs_j, action)  # [N]
        present = 1.0 - torch.eye(n, dtype=action.dtype, device=action.device)  # [j, n]: agent j masked
        variants = mask_agent_actions(action.unsqueeze(1).expand(N, n, *action.shape[1:]), present, vector=vector)
        st = None if batch.state is None else batch.state.unsqueeze(-2)
        q_masked = loss._critic(params, st, obs_j.unsqueeze(-2), variants, present.expand(N, n, n))  # [N, j]
        delta = q_masked - q.unsqueeze(-1)
        samples = sampler(torch.Size((N, n, max(n - 1, 1), num_samples, *comp)), action.device, action.dtype)
        adv = {kind: q.unsqueeze(-1) - critic_baseline(loss, kind, batch.state, obs_j, action, samples)
               for kind in BASELINES}
    return MaskedShift(
        steps=N,
        num_samples=num_samples,
        q_mean=float(q.mean()),
        q_std=float(q.std(unbiased=False)),
        shift=delta.abs().mean(0).tolist(),
        shift_mean=delta.mean(0).tolist(),
        advantage_std={kind: a.std(0, unbiased=False).tolist() for kind, a in adv.items()},
        advantage_mean={kind: a.mean(0).tolist() for kind, a in adv.items()},
    )
