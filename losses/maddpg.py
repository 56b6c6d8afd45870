"""MADDPG with the centralised critic ``f_w(s, o, a)`` and the shared recurrent actor: the base of CoDe."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives.utils import ValueEstimators, distance_loss

from .episode import EpisodeBatch, EpisodeLoss
from .ops import (
    agent_features,
    check_loss_args,
    mask_agent_actions,
    masked_mean,
    masked_std,
    pad_valid,
    replace_agent_actions,
    td_lambda_targets,
    td_target,
)

__all__ = ["MADDPGLoss"]


def _default_forward_calls(state_dict, prefix, *args) -> None:
    """Checkpoints written before the call counter existed load with it at 0."""
    state_dict.setdefault(prefix + "forward_calls", torch.zeros((), dtype=torch.long))


def _bound(value: float | Sequence[float]) -> float | torch.Tensor:
    """An action bound as ``torch.clamp`` takes it (a float, or a tensor over the components)."""
    return float(value) if isinstance(value, (int, float)) else torch.as_tensor(value, dtype=torch.float32)


class MADDPGLoss(EpisodeLoss):
    """MADDPG on padded whole-episode batches ``[E, T]``: a centralised critic, a shared actor.

    Critic: ``y_t = r_t + gamma (1 - terminated_t) Qbar(s_{t+1}, o_{t+1}, pi(o_{t+1}))``
    with the target critic and the current actor's next joint action (detached), as in
    the CoDe paper; ``loss_value`` is the masked mean of ``(Q(s_t, o_t, a_t) - y_t)^2`` (or
    smooth L1). ``target_actor``, ``target_noise`` and a critic ensemble (the minimum
    over its members) give TD3's targets, ``lambda_return`` lambda-returns along the episode.

    Actor: for each agent ``i`` the replayed joint action with ``a_i <- pi(tau_i)``,
    ``A_i = Q - b_i`` and ``loss_actor = -mean_{t,i} A_i``. MADDPG's baseline is
    ``b_i = 0``; :class:`~code_torchrl.losses.CoDeLoss` supplies its own through
    :meth:`update_baseline`. Neither loss writes gradients into the other network;
    ``SoftUpdate(loss, tau)`` moves exactly the target parameters.

    Args:
        actor: recurrent policy (e.g. :class:`code_torchrl.models.GRUActor`) reading this
            loss's ``observation``/``is_init`` keys and writing ``loc``, called in recurrent
            mode over ``[E, T + 1]``.
        critic: ``critic(state, joint_obs, joint_action, action_mask) -> [*, 1]`` with
            broadcastable leading dimensions (``[*, n]`` or ``[*, n, d]`` actions), e.g.
            :class:`code_torchrl.models.CentralCritic`; or a TensorDictModule (see
            ``td_critic_input``).

    Keyword Args:
        n_agents: agents ``n`` (checked against the data).
        gamma: discount.
        action_penalty: coefficient of ``mean(pi(tau)^2)`` added to ``loss_actor``.
        value_loss: ``"l2"`` | ``"smooth_l1"`` (TorchRL's ``distance_loss``).
        use_state: read ``state``; ``False`` for critics without a state branch.
        action_low, action_high: the action box (floats or per-component ``[d]``).
        separate_losses: parameters shared by actor and critic are trained by the actor loss only.
        target_actor: keep target actor parameters and take the TD target's next action
            from them (DDPG/TD3); ``False`` is the paper's.
        target_noise, target_noise_clip: TD3's clipped Gaussian noise on that action (0 = none).
        lambda_return: lambda of the critic targets (0: one-step TD, the paper's).
        mask_dropout: probability that each agent's action is masked out (action 0, mask bit 0)
            in a row of the critic's regression, drawn independently per agent and row (0 = off,
            no random numbers drawn). CoDe's baseline asks the critic about joint actions with
            an agent masked; without dropout it is only ever trained with every bit on, so those
            answers are extrapolation. The target of a masked row is the unmasked one,
            ``y = r + gamma Qbar(s', o', pi(o'))`` with every bit on, so ``Q(s, o, a_{-J}, J
            masked)`` regresses onto the mean of ``y`` over the masked agents' actions as the
            replay buffer holds them given the rest: the coalition value of SQDDPG's critic.
            ``q_tot``, ``td_error`` and the actor update read ``Q`` of the whole joint action.
        shield_imitation: coefficient of a term added to ``loss_actor`` that pulls ``pi(tau_i)``
            towards the action a safety shield executed where it changed the proposal: the mean
            of ``(pi(tau_i) - a^shield_i)^2`` over the changed decisions (0 = off; a mean over
            them, not over all steps, so the weight does not shrink with how rarely it acts). Reads ``shield_action``
            and ``shield_changed`` (``code_torchrl.shield_feedback`` writes them); logged as
            ``imitation`` (an output key only when on). May be changed between updates (annealing).

    Output keys: ``loss_actor``, ``loss_value`` and detached diagnostics ``q_tot``,
    ``td_error`` and, on the updates that compute one, ``baseline``, ``advantage_mean``,
    ``advantage_std``; means over valid steps.
    """

    @dataclass
    class _AcceptedKeys(EpisodeLoss._AcceptedKeys):
        """:class:`EpisodeLoss`'s keys and, read only with ``shield_imitation > 0``:

        Attributes:
            shield_action: the action the shield executed ``[E, T, n, 1]``.
            shield_changed: whether it changed the actor's proposal ``[E, T, n, 1]`` (bool).
        """

        shield_action: NestedKey = ("agents", "shield_action")
        shield_changed: NestedKey = ("agents", "shield_changed")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_actor", "loss_value", "q_tot", "baseline", "advantage_mean", "advantage_std", "td_error"]
    critic_signature = "critic(state, joint_obs, joint_action, action_mask) -> [*, 1]"
    td_critic_input = ("[*, n, D + d + 1 (+ S with use_state)]: each agent's observation, its action (zero where "
                       "masked), its mask bit (and the state); Q is the mean of its [*, n, 1] output over the agents, "
                       "so a centralised MultiAgentMLP(D + d + 1, 1, n, centralized=True) fits")

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        *,
        n_agents: int,
        gamma: float = 0.99,
        action_penalty: float = 0.0,
        value_loss: str = "l2",
        use_state: bool = True,
        action_low: float | Sequence[float] = -1.0,
        action_high: float | Sequence[float] = 1.0,
        separate_losses: bool = False,
        target_actor: bool = False,
        target_noise: float = 0.0,
        target_noise_clip: float = 0.5,
        lambda_return: float = 0.0,
        mask_dropout: float = 0.0,
        shield_imitation: float = 0.0,
    ):
        check_loss_args(n_agents=n_agents, gamma=gamma, action_penalty=action_penalty, value_loss=value_loss)
        if not (math.isfinite(target_noise) and target_noise >= 0.0):
            raise ValueError(f"target_noise={target_noise!r} is invalid; allowed: a float >= 0")
        if not (math.isfinite(target_noise_clip) and target_noise_clip > 0.0):
            raise ValueError(f"target_noise_clip={target_noise_clip!r} is invalid; allowed: a float > 0")
        if not 0.0 <= lambda_return <= 1.0:
            raise ValueError(f"lambda_return={lambda_return!r} is invalid; allowed: a float in [0, 1]")
        if not 0.0 <= mask_dropout < 1.0:
            raise ValueError(f"mask_dropout={mask_dropout!r} is invalid; allowed: a float in [0, 1)")
        if not (math.isfinite(shield_imitation) and shield_imitation >= 0.0):
            raise ValueError(f"shield_imitation={shield_imitation!r} is invalid; allowed: a float >= 0")
        super().__init__()
        self.n_agents = n_agents
        self.gamma = float(gamma)
        self.action_penalty = float(action_penalty)
        self.value_loss_type = value_loss
        self.uses_state = bool(use_state)
        self.action_low, self.action_high = _bound(action_low), _bound(action_high)
        self.use_target_actor = bool(target_actor)
        self.target_noise, self.target_noise_clip = float(target_noise), float(target_noise_clip)
        self.lambda_return = float(lambda_return)
        self.mask_dropout = float(mask_dropout)
        self.shield_imitation = float(shield_imitation)
        if self.shield_imitation:
            self.out_keys = [*self.out_keys, "imitation"]
        # a critic ensemble (models.CriticEnsemble, TD3's twin critics) answers with one
        # column per member: TD targets take their minimum, everything else member 0
        self.n_critics = int(getattr(critic, "n_members", 1))
        # updates so far, saved with the loss: CoDe computes its baseline on every k-th one
        self.register_buffer("forward_calls", torch.zeros((), dtype=torch.long))
        self._register_load_state_dict_pre_hook(_default_forward_calls)

        self.check_critic(critic)
        self.convert_to_functional(actor, "actor_network", create_target_params=self.use_target_actor)
        policy_params = list(actor.parameters()) if separate_losses else None
        self.convert_to_functional(
            critic, "value_network", create_target_params=True, compare_against=policy_params
        )

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """``TD0`` (one-step targets) or ``TDLambda`` (``lmbda``): lambda-returns along the replayed
        episode; ``make_value_estimator(ValueEstimators.TDLambda, lmbda=0.8, gamma=0.95)`` equals
        ``lambda_return=0.8, gamma=0.95`` at construction."""
        if value_type is ValueEstimators.TDLambda:
            unknown = set(hyperparams) - {"gamma", "lmbda", "device"}
            if unknown:
                raise TypeError(f"unsupported value-estimator arguments {sorted(unknown)}; allowed: 'gamma', 'lmbda'")
            lmbda = float(hyperparams.get("lmbda", 0.95))
            if not 0.0 <= lmbda <= 1.0:
                raise ValueError(f"lmbda={lmbda!r} is invalid; allowed: a float in [0, 1]")
            self.lambda_return = lmbda
            if "gamma" in hyperparams:
                self.gamma = float(hyperparams["gamma"])
            self.value_type = ValueEstimators.TDLambda
            return self
        super().make_value_estimator(value_type, **hyperparams)
        self.lambda_return = 0.0
        return self

    # --------------------------------------------------------------- critic
    def _critic(self, params, state, obs, action, mask=None, every_member: bool = False) -> torch.Tensor:
        """Critic with the given parameters: ``[*]``, or ``[*, k]`` for all ``k`` ensemble members."""
        with params.to_module(self.value_network, preserve_module_state=False):
            if self.td_critic:
                n = self.n_agents
                vector = action.ndim == obs.ndim + 1  # [*, n, d]; scalar actions are [*, n]
                act = action if vector else action.unsqueeze(-1)
                if mask is None:
                    mask = act.new_ones(act.shape[:-1])
                features = agent_features(obs.reshape(*obs.shape[:-1], n, -1), act, mask, state)
                q = self._call_td_critic(features).mean(-2)
                return q if every_member else q.squeeze(-1)
            if self.n_critics == 1:
                q = self.value_network(state, obs, action, mask)
                return q if every_member else q.squeeze(-1)
            if every_member:
                return self.value_network(state, obs, action, mask)
            return self.value_network(state, obs, action, mask, member=0).squeeze(-1)

    def _next_actions(self, batch: EpisodeBatch, next_loc: torch.Tensor) -> torch.Tensor:
        """The next joint action of the TD target: the target actor's if kept, optionally smoothed (TD3)."""
        with torch.no_grad():
            if self.use_target_actor:
                rollout = self.actor_rollout(batch, self.target_actor_network_params)
                next_loc = batch.valid(rollout[:, 1:])
            if self.target_noise:
                noise = (torch.randn_like(next_loc) * self.target_noise).clamp(-self.target_noise_clip,
                                                                               self.target_noise_clip)
                next_loc = self.clip_action(next_loc + noise)
        return next_loc

    def clip_action(self, action: torch.Tensor) -> torch.Tensor:
        """``action`` clamped to the action box ``[action_low, action_high]``."""
        low, high = (b.to(action) if isinstance(b, torch.Tensor) else b for b in (self.action_low, self.action_high))
        return torch.clamp(action, low, high)

    def _dropout_mask(self, action: torch.Tensor, lead: int) -> torch.Tensor | None:
        """Present bits ``[N, n]`` of the critic's regression rows (``mask_dropout``), ``None`` when off."""
        if not self.mask_dropout:
            return None
        shape = action.shape[: lead + 1]
        return (torch.rand(shape, device=action.device) >= self.mask_dropout).to(action.dtype)

    # ----------------------------------------------------------------- loss
    def update_baseline(self, batch: EpisodeBatch, joint_obs: torch.Tensor) -> torch.Tensor | None:
        """The per-agent baseline ``b [N, n]`` of this update, or ``None`` when it is not computed.

        MADDPG: ``b_i = 0``, so the advantage is ``Q`` itself.
        """
        return batch.action.new_zeros(batch.action.shape[: joint_obs.ndim])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        padded = self.checked_batch(tensordict, scalar_actions=False)
        batch, loc, next_loc = self.compact_with_actor(padded)  # [N] valid steps: the critics never see padding
        next_loc = self._next_actions(padded, next_loc)
        obs_j, next_obs_j = batch.joint_observation(), batch.joint_next_observation()

        loss_value, q, td_abs = self._value_loss(batch, obs_j, next_obs_j, next_loc, padded)
        b = self.update_baseline(batch, obs_j)
        self.forward_calls += 1
        with_baseline = b is not None
        if not with_baseline:  # the same gradient; the diagnostics below are left out
            b = batch.action.new_zeros(batch.action.shape[: obs_j.ndim])
        loss_actor, adv = self._actor_loss(batch, obs_j, loc, q.detach(), b)
        if self.action_penalty:
            loss_actor = loss_actor + self.action_penalty * masked_mean(loc.pow(2), batch.mask)
        diagnostics: dict[str, torch.Tensor] = {}
        if self.shield_imitation:
            imitation = self._shield_imitation(tensordict, padded.mask, loc)
            loss_actor = loss_actor + self.shield_imitation * imitation
            diagnostics["imitation"] = imitation.detach()

        mask = batch.mask
        with torch.no_grad():
            out = {"q_tot": masked_mean(q.detach(), mask), "td_error": td_abs, **diagnostics}
            if with_baseline:
                out.update({
                    "baseline": masked_mean(b, mask),
                    "advantage_mean": masked_mean(adv.detach(), mask),
                    "advantage_std": masked_std(adv.detach(), mask),
                })
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, **out}, batch_size=[])

    def _extra_in_keys(self):
        if not self.shield_imitation:
            return ()
        return (self.tensor_keys.shield_action, self.tensor_keys.shield_changed)

    def _shield_imitation(self, tensordict: TensorDictBase, mask: torch.Tensor, loc: torch.Tensor) -> torch.Tensor:
        """The mean of ``(pi(tau_i) - a^shield_i)^2`` over the changed decisions of the valid steps
        (``loc [N, n(, d)]``)."""
        target = tensordict.get(self.tensor_keys.shield_action)[mask].reshape(loc.shape)
        changed = tensordict.get(self.tensor_keys.shield_changed)[mask].reshape(loc.shape[:2]).to(loc.dtype)
        err = (loc - target.to(loc.dtype)).pow(2)
        if err.ndim > 2:
            err = err.sum(-1)
        return (changed * err).sum() / changed.sum().clamp_min(1.0)

    def _value_loss(self, batch: EpisodeBatch, obs_j, next_obs_j, next_loc, padded: EpisodeBatch):
        present = self._dropout_mask(batch.action, batch.mask.ndim)
        action = (batch.action if present is None
                  else mask_agent_actions(batch.action, present, vector=batch.vector_actions))
        q_all = self._critic(self.value_network_params, batch.state, obs_j, action, present,
                             every_member=True)  # [N, k]
        with torch.no_grad():
            q_next = self._critic(self.target_value_network_params, batch.next_state, next_obs_j, next_loc,
                                  every_member=True).amin(-1)  # clipped double Q with an ensemble
            if self.lambda_return:
                # lambda-returns along each padded episode (the replayed actions' rewards, bootstrapped
                # by the target critic at every step), back on the valid steps
                y = td_lambda_targets(padded.reward, padded.terminated, padded.mask, pad_valid(q_next, padded.mask),
                                      self.gamma, self.lambda_return)
                y = padded.valid(y).unsqueeze(-1)
            else:
                y = td_target(batch.reward, batch.terminated, q_next, self.gamma).unsqueeze(-1)
        err = distance_loss(q_all, y.expand_as(q_all), self.value_loss_type)
        loss = masked_mean(err.sum(-1), batch.mask)  # each member fits the same target
        if present is None:
            q = q_all[..., 0]
        else:  # what the actor and the diagnostics read: Q of the whole joint action
            with torch.no_grad():
                q = self._critic(self.value_network_params, batch.state, obs_j, batch.action)
        td_abs = masked_mean((q - y[..., 0]).detach().abs(), batch.mask)
        return loss, q, td_abs

    def _actor_loss(self, batch: EpisodeBatch, obs_j, loc, q_tot, b) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loss_actor, A [N, n])`` of the deterministic update: ``a_i <- pi(tau_i)``, ``A_i = Q - b_i``."""
        adv = self.q_with_own_actions(batch, obs_j, loc) - b
        return -masked_mean(adv, batch.mask), adv

    def q_with_own_actions(self, batch: EpisodeBatch, obs_j: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
        """``Q_i [N, n]``: the replayed joint action with agent ``i``'s action replaced by ``own_i``
        (every mask bit on), from the online critic; gradients reach ``own`` only."""
        variants = replace_agent_actions(batch.action, own, vector=batch.vector_actions)  # [N, n, n(, d)]
        st = None if batch.state is None else batch.state.unsqueeze(-2)
        return self._critic(self._cached_detached_value_params, st, obs_j.unsqueeze(-2), variants)
