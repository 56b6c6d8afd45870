"""CoDe: MADDPG plus the counterfactual coalition baseline (paper, Algorithm 2)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from .episode import EpisodeBatch
from .maddpg import MADDPGLoss
from .ops import (
    ActionSampler,
    coalition_counterfactuals,
    default_action_variants,
    masked_mean,
    masked_std,
    uniform_action_sampler,
)

__all__ = ["CoDeLoss", "BASELINES", "critic_baseline"]

BASELINES = ("counterfactual", "default_action")
_ACTOR_UPDATES = ("dpg", "stochastic", "on_policy")
_SCORE_FUNCTION = ("stochastic", "on_policy")  # the updates that weight grad log mu by the advantage


def critic_baseline(
    loss: MADDPGLoss,
    baseline: str,
    state: torch.Tensor | None,
    joint_obs: torch.Tensor,
    action: torch.Tensor,
    samples: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-agent baseline ``b [*, n]`` of kind ``baseline`` from ``loss``'s online critic (no gradient).

    A function of any :class:`MADDPGLoss` (its critic takes the mask bits), so the diagnostics
    can ask a MADDPG critic the same questions. ``samples [*, n, J, K(, d)]`` are the
    counterfactual baseline's ``K`` actions for agent ``i`` per coalition (needed for it).
    """
    lead = joint_obs.shape[:-1]
    vector = action.ndim > len(lead) + 1
    n = action.shape[len(lead)]
    comp = action.shape[len(lead) + 1 :]  # () or (d,)
    params = loss._cached_detached_value_params
    st = None if state is None else state.unsqueeze(-2)
    ob = joint_obs.unsqueeze(-2)
    with torch.no_grad():
        if baseline == "default_action":
            variants, vmask = default_action_variants(action, vector=vector)
            return loss._critic(params, st, ob, variants, vmask)
        if baseline != "counterfactual":
            raise ValueError(f"baseline={baseline!r} is invalid; allowed: {', '.join(BASELINES)}")
        if samples is None:
            raise ValueError("the counterfactual baseline needs its samples [*, n, J, K(, d)]; got samples=None")
        cf, cmask = coalition_counterfactuals(action, samples, vector=vector)  # [*, n, J, K, n(, d)]
        cf, cmask = cf.reshape(*lead, -1, n, *comp), cmask.reshape(*lead, -1, n)
        q = _chunked_over_steps(lambda rows: loss._critic(params, *_rows(rows, st, ob, cf, cmask)), lead,
                                cf.shape[len(lead)])
        return q.reshape(*lead, n, -1).mean(-1)


#: joint actions per critic call in the counterfactual baseline: n (n - 1) K of them per step
#: (560 on 8U4O at K = 10); in one call their activations took gigabytes, each page-faulted in
#: anew, where calls of this size reuse a few megabytes
BASELINE_QUERIES_PER_CALL = 2048


def _rows(rows: slice, *tensors: torch.Tensor | None) -> list[torch.Tensor | None]:
    """``tensors`` restricted to the steps ``rows`` of their flattened leading dimensions (``None`` kept)."""
    return [None if x is None else x[rows] for x in tensors]


def _chunked_over_steps(critic, lead: torch.Size, queries: int) -> torch.Tensor:
    """``critic(rows) -> [rows, queries]`` over all steps of ``lead``, a few steps at a time."""
    if len(lead) != 1:  # the losses pass the valid steps [N]; other layouts run in one call
        return critic(slice(None))
    per_call = max(1, BASELINE_QUERIES_PER_CALL // max(queries, 1))
    if per_call >= lead[0]:
        return critic(slice(None))
    return torch.cat([critic(slice(start, start + per_call)) for start in range(0, lead[0], per_call)])


class CoDeLoss(MADDPGLoss):
    """CoDe and Naive Default: :class:`~code_torchrl.losses.MADDPGLoss` with a per-agent baseline.

    Baseline ``b_i`` (online critic, no gradient):

    * ``"counterfactual"`` (Algorithm 2): for each other agent ``j``, ``a_j`` masked out
      and ``a_i`` replaced by ``K`` uniform samples from the action box; ``b_i`` is the
      mean of the ``(n - 1) K`` values, all evaluated in one batched call (``n = 1``: the
      coalition is ``{i}``, ``K`` uniform actions, nothing masked);
    * ``"default_action"`` (Naive Default): ``b_i = Q(s, o, a with a_i <- 0)``.

    Actor update:

    * ``"dpg"``: MADDPG's, Eq. (2) of the paper. ``b_i`` has no gradient path there, so
      the gradient is MADDPG's and the baseline only a diagnostic (computed on every
      ``baseline_every``-th update);
    * ``"stochastic"``: a Gaussian policy ``N(pi(tau_i), sigma^2)`` and
      ``loss_actor = -mean log mu(a_i | tau_i) * A_i`` with ``A_i = Q(s, o, a) - b_i``
      (detached; replayed exploration actions are treated as samples of ``mu``, which they
      are not: they come from earlier, epsilon-mixed policies);
    * ``"on_policy"`` (Lemma 1 as stated, ``a_i ~ mu_theta``): at update time
      ``a~_i ~ N(pi(tau_i), sigma^2)``, ``A_i = Q(s, o, clip(a~_i), a_{-i}) - b_i`` with the
      others' replayed actions and the same ``b_i``, and ``loss_actor = -mean log mu(a~_i |
      tau_i) * A_i`` (detached): an unbiased estimate of the gradient of ``E_mu[Q]`` at the
      replayed states and ``a_{-i}``.

    Keyword Args:
        baseline, actor_update: as above.
        num_samples: ``K`` uniform actions per coalition.
        sigma: standard deviation of the Gaussian policy (``"stochastic"``, ``"on_policy"``).
        normalize_advantage: standardise ``A_i`` over the batch (``"stochastic"``, ``"on_policy"``).
        action_sampler: ``sampler(shape, device, dtype)`` for the ``K`` actions, ``shape =
            [*, n, J, K(, d)]``; defaults to uniform on the action box (global torch RNG).
        baseline_every: with ``"dpg"``, compute the baseline on every ``k``-th update only.
        The others as for :class:`~code_torchrl.losses.MADDPGLoss`.
    """

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        *,
        n_agents: int,
        baseline: str = "counterfactual",
        actor_update: str = "dpg",
        num_samples: int = 10,
        sigma: float = 0.2,
        normalize_advantage: bool = False,
        action_low: float | Sequence[float] = -1.0,
        action_high: float | Sequence[float] = 1.0,
        action_sampler: ActionSampler | None = None,
        baseline_every: int = 1,
        **maddpg: Any,
    ):
        if baseline not in BASELINES:
            raise ValueError(f"baseline={baseline!r} is invalid; allowed: {', '.join(BASELINES)}")
        if actor_update not in _ACTOR_UPDATES:
            raise ValueError(f"actor_update={actor_update!r} is invalid; allowed: {', '.join(_ACTOR_UPDATES)}")
        if not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples={num_samples!r} is invalid; allowed: an int >= 1")
        if not sigma > 0.0:
            raise ValueError(f"sigma={sigma!r} is invalid; allowed: a float > 0")
        if not isinstance(baseline_every, int) or baseline_every < 1:
            raise ValueError(f"baseline_every={baseline_every!r} is invalid; allowed: an int >= 1")
        if baseline_every > 1 and actor_update != "dpg":
            raise ValueError(
                f"baseline_every={baseline_every} is invalid with actor_update={actor_update!r}; the score-function "
                "updates need the baseline on every step (allowed: 1)"
            )
        if normalize_advantage and actor_update not in _SCORE_FUNCTION:
            raise ValueError(
                f"normalize_advantage=True is invalid with actor_update={actor_update!r}; allowed only with "
                f"{' or '.join(map(repr, _SCORE_FUNCTION))}"
            )
        super().__init__(actor, critic, n_agents=n_agents, action_low=action_low, action_high=action_high, **maddpg)
        self.baseline = baseline
        self.actor_update = actor_update
        self.num_samples = num_samples
        self.sigma = float(sigma)
        self.normalize_advantage = bool(normalize_advantage)
        self.action_sampler = action_sampler or uniform_action_sampler(action_low, action_high)
        self.baseline_every = baseline_every

    def compute_baseline(
        self,
        state: torch.Tensor | None,
        joint_obs: torch.Tensor,
        action: torch.Tensor,
        samples: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-agent baseline ``b [*, n]`` from the online critic (no gradient).

        ``state [*, S]`` (or ``None``), ``joint_obs [*, n * D]``, ``action [*, n]`` (or
        ``[*, n, d]``); ``samples [*, n, J, K(, d)]`` (``J = max(n - 1, 1)``) replace the
        counterfactual baseline's draws from ``action_sampler``.
        """
        if self.baseline == "counterfactual" and samples is None:
            lead = joint_obs.shape[:-1]
            n, comp = action.shape[len(lead)], action.shape[len(lead) + 1 :]  # comp: () or (d,)
            shape = (*lead, n, max(n - 1, 1), self.num_samples, *comp)
            samples = self.action_sampler(torch.Size(shape), action.device, action.dtype)
        return critic_baseline(self, self.baseline, state, joint_obs, action, samples)

    def update_baseline(self, batch: EpisodeBatch, joint_obs: torch.Tensor) -> torch.Tensor | None:
        """:meth:`compute_baseline` on every ``baseline_every``-th update (the counter is saved with
        the loss, so a resumed run draws the same samples as an uninterrupted one)."""
        if int(self.forward_calls) % self.baseline_every:
            return None
        return self.compute_baseline(batch.state, joint_obs, batch.action)

    def _actor_loss(self, batch: EpisodeBatch, obs_j, loc, q_tot, b) -> tuple[torch.Tensor, torch.Tensor]:
        if self.actor_update == "dpg":
            return super()._actor_loss(batch, obs_j, loc, q_tot, b)
        mask = batch.mask
        if self.actor_update == "on_policy":
            with torch.no_grad():
                sample = loc.detach() + self.sigma * torch.randn_like(loc)
                # A draw outside the action box is clipped (as the exploration clips what it writes), so
                # the policy is a~ ~ N(pi, sigma^2) followed by the clip: the critic scores the clipped
                # action, the log-density is of the unclipped draw. E_{a~}[Q(clip(a~))] is an expectation
                # over a plain Gaussian, whose score function is unbiased for any integrand; the clipped
                # value has point masses at the bounds, where the Gaussian density is not its density.
                adv = self.q_with_own_actions(batch, obs_j, self.clip_action(sample)) - b  # [N, n]
        else:  # stochastic: the replayed actions taken as draws of mu
            sample = batch.action
            adv = q_tot.unsqueeze(-1) - b  # [N, n]
        weight = adv
        if self.normalize_advantage:
            weight = (adv - masked_mean(adv, mask)) / (masked_std(adv, mask) + 1e-8)
        log_prob = torch.distributions.Normal(loc, self.sigma).log_prob(sample)
        if batch.vector_actions:
            log_prob = log_prob.sum(-1)  # isotropic Gaussian over the d components
        return -masked_mean(log_prob * weight.detach(), mask), adv
