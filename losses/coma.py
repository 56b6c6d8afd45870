"""COMA (Foerster et al., AAAI 2018) over discretised headings, trained on-policy.

The paper applies COMA to the continuous heading by sampling a fixed set of actions
from ``[-90, 90]`` degrees. The actor (:class:`code_torchrl.models.CategoricalGRUActor`)
chooses one of ``n_bins`` bins whose centres are ``linspace(-1, 1, n_bins)`` (times
``max_turn``); the default is 11 bins so that 0 (straight ahead) is one of them
(:func:`code_torchrl.models.heading_bins`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from .episode import EpisodeLoss
from .ops import check_loss_args, epsilon_mixed_probs, pad_valid, td_lambda_targets

__all__ = ["ComaLoss"]


class ComaLoss(EpisodeLoss):
    """COMA's counterfactual advantage with a per-bin critic, as in pymarl's COMA learner.

    Policy: ``pi_i = (1 - eps) softmax(logits_i) + eps / U`` - the same eps-mixed policy
    that acted (``eps`` is read from the batch, written by
    :class:`code_torchrl.models.CategoricalExploration`; 0 if absent).

    Critic ``Q(s, o, u_{-i}, i) -> [U]`` (e.g. :class:`code_torchrl.models.ComaCritic`):
    one value per bin of agent ``i`` given the other agents' chosen bins.

    * ``loss_value = mean_{t,i} (Q_i(s_t, u_t) - G^lambda_{t,i})^2`` with TD(lambda)
      targets (:func:`~code_torchrl.losses.td_lambda_targets`) built from the *target*
      critic at the next step's joint action: the action taken at ``t + 1`` inside an
      episode, a sample from the current policy after a truncated episode's last step
      (pymarl also picks actions in the final state). Hard-copy the target with
      ``torchrl.objectives.HardUpdate(loss, value_network_update_interval=...)``.
    * ``A_i = Q_i(s, (u_{-i}, u_i)) - sum_u' pi_i(u' | tau_i) Q_i(s, (u_{-i}, u'))`` from
      the online critic (detached), ``loss_actor = -mean_{t,i} A_i log pi_i(u_i | tau_i)
      - alpha * mean H(softmax(logits_i))``, ``alpha = entropy_coef``: the bonus is on the actor's
      own policy, not the eps-mixed one (whose entropy is near uniform while eps is large).
    * With ``target_entropy_weight`` w, ``alpha`` is learned (``log_alpha``), as TorchRL's discrete
      SAC learns its temperature: ``loss_alpha = log_alpha * (mean H - w log U)`` (detached
      entropy) raises ``alpha`` while the policy's entropy is below ``w log U`` and lowers it
      above, never below ``entropy_coef`` (``log_alpha`` is projected onto ``>= log entropy_coef``
      before each use: while the young policy is above the target, an unbounded ``alpha`` would
      fall for as many steps as it then needs to climb back once the policy collapses). Pymarl's
      COMA has no entropy term; this keeps a categorical policy trained on small on-policy batches
      from collapsing onto one bin before its critic can tell the bins apart (docs/results/comparisons.md).

    Train it on-policy: each collected batch once, right after it is collected.

    Args:
        actor: ``CategoricalGRUActor`` writing ``logits`` ``[.., n, U]`` in recurrent mode.
        critic: ``ComaCritic`` (``critic(state, joint_obs, others, agent) -> [*, U]`` and
            ``critic.action_inputs(index)``).

    Keyword Args:
        n_agents, n_bins: agents and heading bins ``U``.
        gamma: discount; td_lambda: ``lambda`` of the critic targets (pymarl: 0.8).
        entropy_coef: weight ``alpha`` of the policy entropy bonus (pymarl: none); with
            ``target_entropy_weight``, its initial and smallest value (then > 0).
        target_entropy_weight: ``None`` (a fixed ``alpha``) or ``w`` in (0, 1]: learn ``alpha``
            so that the entropy tracks ``w log U`` (train ``log_alpha`` with its own optimiser;
            ``loss_alpha`` is its only term).
        use_state, separate_losses: as for :class:`~code_torchrl.losses.CoDeLoss`.

    Output keys: ``loss_actor``, ``loss_value`` and detached ``q_taken`` (mean
    ``Q_i(s, u)``), ``baseline`` (mean counterfactual baseline), ``advantage_mean``,
    ``advantage_std``, ``entropy`` (of the eps-mixed policy that acted), ``policy_entropy`` (of the
    actor's own softmax), ``td_error``, ``alpha``; ``loss_alpha`` with a target entropy.
    """

    @dataclass
    class _AcceptedKeys(EpisodeLoss._AcceptedKeys):
        """Keys of :class:`EpisodeLoss` plus the categorical policy's.

        Attributes:
            logits: key the actor writes its logits to ``[.., n, U]``.
            action_index: chosen bin ``[E, T, n, 1]`` (long).
            epsilon: exploration ``eps`` the action was drawn with ``[E, T, 1]``.
        """

        logits: NestedKey = ("agents", "logits")
        action_index: NestedKey = ("agents", "action_index")
        epsilon: NestedKey = "epsilon"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    out_keys = ["loss_actor", "loss_value", "q_taken", "baseline", "advantage_mean", "advantage_std", "entropy",
                "td_error", "policy_entropy", "alpha"]

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        *,
        n_agents: int,
        n_bins: int,
        gamma: float = 0.99,
        td_lambda: float = 0.8,
        entropy_coef: float = 0.0,
        target_entropy_weight: float | None = None,
        use_state: bool = True,
        separate_losses: bool = False,
    ):
        if not isinstance(n_bins, int) or n_bins < 2:
            raise ValueError(f"n_bins={n_bins!r} is invalid; allowed: an int >= 2")
        check_loss_args(n_agents=n_agents, gamma=gamma)
        if not 0.0 <= td_lambda <= 1.0:
            raise ValueError(f"td_lambda={td_lambda!r} is invalid; allowed: a float in [0, 1]")
        if entropy_coef < 0.0:
            raise ValueError(f"entropy_coef={entropy_coef!r} is invalid; allowed: a float >= 0")
        if target_entropy_weight is not None:
            if not 0.0 < target_entropy_weight <= 1.0:
                raise ValueError(f"target_entropy_weight={target_entropy_weight!r} is invalid; "
                                 "allowed: None or a float in (0, 1]")
            if entropy_coef <= 0.0:
                raise ValueError(f"entropy_coef={entropy_coef!r} is invalid with a target entropy; "
                                 "allowed: a float > 0 (the initial alpha)")
        super().__init__()
        self.n_agents, self.n_bins = n_agents, n_bins
        self.gamma, self.td_lambda, self.entropy_coef = float(gamma), float(td_lambda), float(entropy_coef)
        self.uses_state = bool(use_state)
        self._init_actor_critic(actor, critic, separate_losses)
        if target_entropy_weight is None:
            self.log_alpha = None
        else:
            self.target_entropy = float(target_entropy_weight) * math.log(n_bins)
            self.log_alpha = nn.Parameter(torch.tensor(math.log(entropy_coef)))

    @property
    def alpha(self) -> torch.Tensor:
        """The entropy bonus's weight now (detached)."""
        if self.log_alpha is None:
            return torch.tensor(self.entropy_coef)
        return self.log_alpha.detach().exp().clamp_min(self.entropy_coef)

    #: TD(lambda) targets and the on-policy update need whole episodes
    accepts_transitions = False

    def _extra_in_keys(self):
        k = self.tensor_keys
        return [k.action_index, k.epsilon]

    def bin_values(self, params, state, joint_obs, index: torch.Tensor) -> torch.Tensor:
        """``Q_i(s, o, u_{-i}, .)`` ``[*, n, U]`` for the joint choice ``index [*, n]``."""
        others, agent = self.value_network.action_inputs(index, joint_obs.dtype)
        st = None if state is None else state.unsqueeze(-2)
        return self._call_critic(params, st, joint_obs.unsqueeze(-2), others, agent)

    @staticmethod
    def counterfactual_baseline(probs: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """``b_i = sum_u' pi_i(u') Q_i(s, (u_{-i}, u'))``: ``probs``, ``q`` ``[*, n, U]`` -> ``[*, n]``."""
        return (probs * q).sum(-1)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        batch = self.checked_batch(tensordict)
        mask = batch.mask
        E, T, n = batch.action.shape
        index = self.padded(tensordict, k.action_index, mask).reshape(E, T, n).long()
        if tensordict.get(k.epsilon, None) is not None:
            eps = self.padded(tensordict, k.epsilon, mask).reshape(E, T, 1, 1)
        else:
            eps = torch.zeros(E, T, 1, 1, device=mask.device)

        logits = self.actor_outputs(batch, k.logits)  # [E, T + 1, n, U]
        if logits.shape[-1] != self.n_bins:
            raise ValueError(f"the actor writes {logits.shape[-1]} logits "
                             f"but the loss was built with n_bins={self.n_bins}")
        probs = epsilon_mixed_probs(logits[:, :-1], eps)  # [E, T, n, U]
        next_probs = epsilon_mixed_probs(logits[:, 1:].detach(), eps)
        # next joint action: the one taken at t + 1, or (after an episode's last step) a policy sample
        shifted = torch.cat([index[:, 1:], torch.zeros_like(index[:, :1])], 1)
        cont = torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], 1)

        pv, npv = batch.valid(probs), batch.valid(next_probs)  # [N, n, U]
        idx, cont_v, shifted_v = batch.valid(index), batch.valid(cont), batch.valid(shifted)
        with torch.no_grad():
            sampled = torch.multinomial(npv.reshape(-1, self.n_bins), 1).reshape(idx.shape)
        next_idx = torch.where(cont_v.unsqueeze(-1), shifted_v, sampled)
        cbatch = batch.compact()
        obs_j, next_obs_j = cbatch.joint_observation(), cbatch.joint_next_observation()

        q_all = self.bin_values(self.value_network_params, cbatch.state, obs_j, idx)  # [N, n, U]
        q_taken = q_all.gather(-1, idx.unsqueeze(-1)).squeeze(-1)  # [N, n]
        with torch.no_grad():
            qn_all = self.bin_values(self.target_value_network_params, cbatch.next_state, next_obs_j, next_idx)
            qn_taken = qn_all.gather(-1, next_idx.unsqueeze(-1)).squeeze(-1)
            y = td_lambda_targets(batch.reward, batch.terminated, mask, pad_valid(qn_taken, mask),
                                  self.gamma, self.td_lambda)
            y = batch.valid(y)
        loss_value = (q_taken - y).pow(2).mean()

        q_det = q_all.detach()
        baseline = self.counterfactual_baseline(pv.detach(), q_det)
        adv = q_taken.detach() - baseline
        log_pi = pv.gather(-1, idx.unsqueeze(-1)).squeeze(-1).clamp_min(1e-10).log()
        entropy = -(pv * pv.clamp_min(1e-10).log()).sum(-1)
        own = torch.log_softmax(batch.valid(logits[:, :-1]), -1)  # the actor's own policy, without eps
        policy_entropy = -(own.exp() * own).sum(-1)
        loss_actor = -(adv * log_pi).mean()
        if self.log_alpha is not None:
            with torch.no_grad():  # projected: alpha never below entropy_coef
                self.log_alpha.clamp_(min=math.log(self.entropy_coef))
        alpha = self.alpha.to(entropy.device)
        if self.log_alpha is not None or self.entropy_coef:
            loss_actor = loss_actor - alpha * policy_entropy.mean()
        losses = {"loss_actor": loss_actor, "loss_value": loss_value}
        if self.log_alpha is not None:
            losses["loss_alpha"] = self.log_alpha * (policy_entropy.detach().mean() - self.target_entropy)
        with torch.no_grad():
            out = {
                "q_taken": q_taken.mean(),
                "baseline": baseline.mean(),
                "advantage_mean": adv.mean(),
                "advantage_std": adv.std(unbiased=False),
                "entropy": entropy.mean(),
                "td_error": (q_taken - y).abs().mean(),
                "policy_entropy": policy_entropy.mean(),
                "alpha": alpha,
            }
        return TensorDict({**losses, **out}, batch_size=[])
