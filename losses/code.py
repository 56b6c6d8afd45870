"""CoDe objective: centralised critic, counterfactual coalition baseline, shared recurrent actor."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from torch import nn
from torchrl.objectives.utils import ValueEstimators, _cache_values

from .common import (
    ActionSampler,
    EpisodeBatch,
    EpisodeLoss,
    agent_features,
    check_loss_args,
    coalition_counterfactuals,
    default_action_variants,
    masked_mean,
    masked_std,
    pad_valid,
    replace_agent_actions,
    td_lambda_targets,
    td_target,
    uniform_action_sampler,
)

__all__ = ["CoDeLoss"]

_BASELINES = ("counterfactual", "default_action")


def _default_forward_calls(state_dict, prefix, *args) -> None:
    """Checkpoints written before the call counter existed load with it at 0."""
    state_dict.setdefault(prefix + "forward_calls", torch.zeros((), dtype=torch.long))


def _bound(value: float | Sequence[float]) -> float | torch.Tensor:
    """An action bound as ``torch.clamp`` takes it (a float, or a tensor over the components)."""
    return float(value) if isinstance(value, (int, float)) else torch.as_tensor(value, dtype=torch.float32)
_ACTOR_UPDATES = ("dpg", "stochastic")


class CoDeLoss(EpisodeLoss):
    """CoDe (and Naive Default) on padded whole-episode batches ``[E, T]``.

    Critic (paper, Eq. for the temporal loss): ``y_t = r_t + gamma (1 - terminated_t)
    Qbar(s_{t+1}, o_{t+1}, pi(o_{t+1}))`` with the *target* critic and the next joint
    action from the current actor (detached), as in the paper; ``target_actor``,
    ``target_noise``, a critic ensemble and ``lambda_return`` give TD3's and λ-return
    targets instead (see the keyword arguments); ``loss_value`` = masked mean of ``(Q(s_t, o_t, a_t) - y_t)^2`` (or smooth L1).

    Baseline ``b_i`` (online critic, no gradient):

    * ``"counterfactual"`` (Algorithm 2): for every other agent ``j`` mask ``a_j`` out
      (action 0, mask bit 0) and replace ``a_i`` by ``K`` samples drawn uniformly from the
      action box ``[action_low, action_high]``; ``b_i`` is the
      mean of the ``(n - 1) K`` critic values. All ``n (n - 1) K`` counterfactual joint
      actions are evaluated in one batched critic call. With ``n = 1`` there is no other
      agent: the coalition is ``{i}`` itself and ``b_i`` is the mean of ``Q`` over ``K``
      uniform actions, nothing masked.
    * ``"default_action"`` (the paper's Naive Default): ``b_i = Q(s, o, a with a_i <- 0)``.

    Actor update (``actor_update``; the two baselines share it, so CoDe and Naive Default
    differ only in ``b_i``):

    * ``"dpg"`` - the letter of the paper's Eq. (2): for each agent ``i`` the joint action
      is the replayed one with ``a_i <- pi(tau_i)`` (MADDPG-style), ``A_i = Q - b_i`` and
      ``loss_actor = -mean_{t,i} A_i``. Beware: ``b_i`` has no gradient path to the actor
      parameters, so this gradient is exactly the MADDPG gradient and does not depend on
      the baseline at all - CoDe and Naive Default coincide; ``b_i`` is then only a
      diagnostic.
    * ``"stochastic"`` - Lemma 1: Gaussian policy ``mu = N(pi(tau_i), sigma^2)``,
      ``loss_actor = -mean_{t,i} log mu(a_i | tau_i) * A_i`` with the replayed action
      ``a_i`` and ``A_i = Q(s, o, a) - b_i`` from the online critic, detached (for
      ``d``-component actions ``mu`` is an isotropic Gaussian: the log-density sums over
      the components). The baseline
      sets the sign and size of each agent's update. Replayed actions come from the
      exploration policy, not from ``mu``; the update treats them as if sampled from ``mu``.

    The default is ``"dpg"``: on 2U1O and 3U2O it learns much faster and more reliably than
    ``"stochastic"`` (docs/results.md), although it makes the baseline a diagnostic only.

    Actions: one scalar per agent (replayed ``[E, T, n, 1]``, the swarm's heading change)
    or ``d`` components per agent (``[E, T, n, d]``, e.g. VMAS's 2-D forces), read from the
    data. The actor then writes ``loc`` ``[.., n, d]`` and the critic takes the joint
    action ``[*, n, d]`` with one mask bit per agent ``[*, n]`` (``CentralCritic(...,
    action_dim=d)``); a masked agent has all ``d`` components 0.

    The actor loss evaluates the critic with detached parameters and the value loss uses
    only critic parameters and detached actor outputs, so neither loss writes gradients
    into the other network. The critic has target parameters
    (``target_value_network_params``), and the actor too with ``target_actor=True``
    (``target_actor_network_params``); ``torchrl.objectives.SoftUpdate(loss, tau=0.01)``
    updates exactly those.

    Args:
        actor: recurrent policy module (e.g. :class:`code_torchrl.models.GRUActor`) reading
            the ``observation`` and ``is_init`` keys of this loss and writing ``loc``; it is
            called in recurrent mode over ``[E, T + 1]``.
        critic: ``nn.Module`` ``critic(state, joint_obs, joint_action, action_mask) -> [*, 1]``
            accepting broadcastable leading dimensions, ``joint_action [*, n]`` (or
            ``[*, n, d]``) and ``action_mask [*, n]`` (e.g. :class:`code_torchrl.models.CentralCritic`).

    Keyword Args:
        n_agents: number of agents ``n`` (checked against the data).
        baseline: ``"counterfactual"`` | ``"default_action"``.
        actor_update: ``"dpg"`` | ``"stochastic"``.
        num_samples: ``K`` uniform actions per coalition (counterfactual baseline).
        gamma: discount.
        sigma: standard deviation of the Gaussian policy (``"stochastic"``).
        normalize_advantage: standardise ``A_i`` over the valid ``(t, i)`` of the batch
            (``"stochastic"`` only; with ``"dpg"`` it would only rescale the gradient).
        action_penalty: coefficient of ``mean(pi(tau)^2)`` added to ``loss_actor``.
        value_loss: ``"l2"`` | ``"smooth_l1"``.
        use_state: read ``state``; set ``False`` for critics without a state branch.
        action_low, action_high: bounds of the action box for the default sampler, floats
            or per-component sequences ``[d]`` (default ``[-1, 1]``).
        action_sampler: ``sampler(shape, device, dtype)`` for the ``K`` counterfactual
            actions, ``shape = [*, n, J, K]`` (``[*, n, J, K, d]`` for vector actions);
            defaults to :func:`uniform_action_sampler` on the action box from the global
            torch RNG.
        separate_losses: if ``True``, parameters shared by actor and critic are trained
            by the actor loss only (as in TorchRL's DDPG).
        target_actor: keep target actor parameters (``target_actor_network_params``,
            moved by the same ``SoftUpdate``) and take the TD target's next action from
            them, as DDPG/TD3 do; ``False`` is the paper's (the current actor, detached).
        target_noise, target_noise_clip: TD3's target-policy smoothing: clipped Gaussian
            noise on the TD target's next action (0 = none).
        lambda_return: critic targets are lambda-returns over the replayed episode
            (``0``: one-step TD, the paper's; ``1``: the discounted return, bootstrapped
            only at truncation). Replayed actions come from older policies, so
            ``lambda > 0`` trades this off-policy bias for faster propagation of the
            terminal rewards (as n-step returns do in D4PG/Ape-X).
        baseline_every: with ``"dpg"``, compute the baseline (a diagnostic there) on every
            ``k``-th call only; the other calls output no ``baseline`` / ``advantage_*``.
        greedy_pull: with ``"dpg"``, also pull each ``pi(tau_i)`` toward the best of
            ``num_samples`` uniform actions for agent ``i`` (the others' replayed actions
            kept) wherever the critic rates it higher, weighted by how much higher
            (coefficient; 0 = off). The deterministic gradient only follows the critic's
            slope, which vanishes between two ways around an obstacle (turn left or
            right); the sampled search looks beyond it.

    A critic with several output columns (:class:`code_torchrl.models.CriticEnsemble`,
    e.g. TD3's twin critics) is trained member by member on the target
    ``r + gamma min_k Qbar_k``; the actor update and the baseline use member 0.

    Output keys: ``loss_actor``, ``loss_value`` and detached diagnostics ``q_tot``
    (mean ``Q(s, o, a)``), ``baseline`` (mean ``b_i``), ``advantage_mean``,
    ``advantage_std`` (of the ``A_i`` used by the actor update, before normalisation),
    ``td_error`` (mean ``|Q - y|``), all means over valid steps.
    """

    actor_network: nn.Module
    value_network: nn.Module
    actor_network_params: TensorDictParams
    value_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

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
        baseline: str = "counterfactual",
        actor_update: str = "dpg",
        num_samples: int = 10,
        gamma: float = 0.99,
        sigma: float = 0.2,
        normalize_advantage: bool = False,
        action_penalty: float = 0.0,
        value_loss: str = "l2",
        use_state: bool = True,
        action_low: float | Sequence[float] = -1.0,
        action_high: float | Sequence[float] = 1.0,
        action_sampler: ActionSampler | None = None,
        separate_losses: bool = False,
        target_actor: bool = False,
        target_noise: float = 0.0,
        target_noise_clip: float = 0.5,
        baseline_every: int = 1,
        lambda_return: float = 0.0,
        greedy_pull: float = 0.0,
    ):
        if baseline not in _BASELINES:
            raise ValueError(f"baseline={baseline!r} is invalid; allowed: {', '.join(_BASELINES)}")
        if actor_update not in _ACTOR_UPDATES:
            raise ValueError(f"actor_update={actor_update!r} is invalid; allowed: {', '.join(_ACTOR_UPDATES)}")
        check_loss_args(n_agents=n_agents, gamma=gamma, action_penalty=action_penalty, value_loss=value_loss)
        if not (math.isfinite(greedy_pull) and greedy_pull >= 0.0):
            raise ValueError(f"greedy_pull={greedy_pull!r} is invalid; allowed: a float >= 0")
        if greedy_pull and actor_update != "dpg":
            raise ValueError(f"greedy_pull={greedy_pull!r} needs actor_update='dpg', not {actor_update!r}")
        if not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples={num_samples!r} is invalid; allowed: an int >= 1")
        if not sigma > 0.0:
            raise ValueError(f"sigma={sigma!r} is invalid; allowed: a float > 0")
        if not (math.isfinite(target_noise) and target_noise >= 0.0):
            raise ValueError(f"target_noise={target_noise!r} is invalid; allowed: a float >= 0")
        if not (math.isfinite(target_noise_clip) and target_noise_clip > 0.0):
            raise ValueError(f"target_noise_clip={target_noise_clip!r} is invalid; allowed: a float > 0")
        if not 0.0 <= lambda_return <= 1.0:
            raise ValueError(f"lambda_return={lambda_return!r} is invalid; allowed: a float in [0, 1]")
        if not isinstance(baseline_every, int) or baseline_every < 1:
            raise ValueError(f"baseline_every={baseline_every!r} is invalid; allowed: an int >= 1")
        if baseline_every > 1 and actor_update != "dpg":
            raise ValueError(
                f"baseline_every={baseline_every} is invalid with actor_update={actor_update!r}; the stochastic "
                "update needs the baseline on every step (allowed: 1)"
            )
        if normalize_advantage and actor_update != "stochastic":
            raise ValueError(
                f"normalize_advantage=True is invalid with actor_update={actor_update!r}; allowed only with 'stochastic'"
            )
        super().__init__()
        self.n_agents = n_agents
        self.baseline = baseline
        self.actor_update = actor_update
        self.num_samples = num_samples
        self.gamma = float(gamma)
        self.sigma = float(sigma)
        self.normalize_advantage = bool(normalize_advantage)
        self.action_penalty = float(action_penalty)
        self.value_loss_type = value_loss
        self.uses_state = bool(use_state)
        self.action_sampler = action_sampler or uniform_action_sampler(action_low, action_high)
        self.action_low, self.action_high = _bound(action_low), _bound(action_high)
        self.use_target_actor = bool(target_actor)
        self.target_noise, self.target_noise_clip = float(target_noise), float(target_noise_clip)
        # a critic ensemble (models.CriticEnsemble, TD3's twin critics) answers with one
        # column per member: TD targets take their minimum, everything else member 0
        self.n_critics = int(getattr(critic, "n_members", 1))
        # under "dpg" the baseline does not enter the gradient: computing it on every k-th
        # call only keeps it as a logged diagnostic. The call counter is saved with the loss
        # so that a resumed run draws the same baseline samples as an uninterrupted one.
        self.baseline_every = baseline_every
        self.lambda_return = float(lambda_return)
        self.greedy_pull = float(greedy_pull)
        if self.greedy_pull:
            self.out_keys = [*self.out_keys, "greedy_gain"]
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
        episode, built in the loss (see :class:`EpisodeLoss` for why not by TorchRL's estimators).

        ``make_value_estimator(ValueEstimators.TDLambda, lmbda=0.8, gamma=0.95)`` is the same as
        ``lambda_return=0.8, gamma=0.95`` at construction.
        """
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
    @property
    @_cache_values
    def _cached_detached_value_params(self):
        return self.value_network_params.detach()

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
                low, high = (b.to(next_loc) if isinstance(b, torch.Tensor) else b for b in (self.action_low, self.action_high))
                next_loc = torch.clamp(next_loc + noise, low, high)
        return next_loc

    def compute_baseline(
        self,
        state: torch.Tensor | None,
        joint_obs: torch.Tensor,
        action: torch.Tensor,
        samples: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Per-agent baseline ``b [*, n]`` from the online critic (no gradient).

        ``state [*, S]`` (or ``None``), ``joint_obs [*, n * D]``, ``action [*, n]`` or, for
        ``d``-component actions, ``[*, n, d]``. For the counterfactual baseline
        ``samples [*, n, J, K]`` (``[*, n, J, K, d]``; ``J = max(n - 1, 1)``) can be given;
        otherwise they are drawn with ``action_sampler``.
        """
        lead = joint_obs.shape[:-1]
        vector = action.ndim > len(lead) + 1
        n = action.shape[len(lead)]
        comp = action.shape[len(lead) + 1 :]  # () or (d,)
        params = self._cached_detached_value_params
        st = None if state is None else state.unsqueeze(-2)
        ob = joint_obs.unsqueeze(-2)
        with torch.no_grad():
            if self.baseline == "default_action":
                variants, vmask = default_action_variants(action, vector=vector)
                return self._critic(params, st, ob, variants, vmask)
            if samples is None:
                shape = (*lead, n, max(n - 1, 1), self.num_samples, *comp)
                samples = self.action_sampler(torch.Size(shape), action.device, action.dtype)
            cf, cmask = coalition_counterfactuals(action, samples, vector=vector)  # [*, n, J, K, n(, d)]
            q = self._critic(params, st, ob, cf.reshape(*lead, -1, n, *comp), cmask.reshape(*lead, -1, n))
            return q.reshape(*lead, n, -1).mean(-1)

    # ----------------------------------------------------------------- loss
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        padded = self.checked_batch(tensordict, scalar_actions=False)
        batch, loc, next_loc = self.compact_with_actor(padded)  # [N] valid steps: the critics never see padding
        next_loc = self._next_actions(padded, next_loc)
        obs_j, next_obs_j = batch.joint_observation(), batch.joint_next_observation()

        loss_value, q, td_abs = self._value_loss(batch, obs_j, next_obs_j, next_loc, padded)
        with_baseline = int(self.forward_calls) % self.baseline_every == 0
        self.forward_calls += 1
        if with_baseline:
            b = self.compute_baseline(batch.state, obs_j, batch.action)
        else:  # (dpg only) the same gradient; the diagnostics below are left out
            b = batch.action.new_zeros(batch.action.shape[: obs_j.ndim])
        loss_actor, adv = self._actor_loss(batch, obs_j, loc, q.detach(), b)
        gain = None
        if self.greedy_pull:
            loss_greedy, gain = self._greedy_loss(batch, obs_j, loc, adv.detach() + b)
            loss_actor = loss_actor + self.greedy_pull * loss_greedy

        mask = batch.mask
        with torch.no_grad():
            out = {"q_tot": masked_mean(q.detach(), mask), "td_error": td_abs}
            if gain is not None:
                out["greedy_gain"] = masked_mean(gain, mask)
            if with_baseline:
                out.update({
                    "baseline": masked_mean(b, mask),
                    "advantage_mean": masked_mean(adv.detach(), mask),
                    "advantage_std": masked_std(adv.detach(), mask),
                })
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, **out}, batch_size=[])

    def _value_loss(self, batch: EpisodeBatch, obs_j, next_obs_j, next_loc, padded: EpisodeBatch):
        q_all = self._critic(self.value_network_params, batch.state, obs_j, batch.action, every_member=True)  # [N, k]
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
        if self.value_loss_type == "l2":
            err = (q_all - y).pow(2)
        else:
            err = F.smooth_l1_loss(q_all, y.expand_as(q_all), reduction="none")
        loss = masked_mean(err.sum(-1), batch.mask)  # each member fits the same target
        q = q_all[..., 0]
        td_abs = masked_mean((q - y[..., 0]).detach().abs(), batch.mask)
        return loss, q, td_abs

    def _greedy_loss(self, batch: EpisodeBatch, obs_j, loc, q_actor) -> tuple[torch.Tensor, torch.Tensor]:
        """Gain-weighted squared distance of ``pi(tau_i)`` to agent ``i``'s best sampled action.

        ``q_actor [N, n]``: ``Q`` with agent ``i``'s action from the actor (the deterministic
        update's ``q_i``). Returns the loss and the gain ``[N, n]`` (0 where no sample beats the actor).
        """
        n, k, vector = self.n_agents, self.num_samples, batch.vector_actions
        with torch.no_grad():
            shape = (loc.shape[0], k, *loc.shape[1:])  # [N, K, n(, d)]
            samples = self.action_sampler(torch.Size(shape), loc.device, loc.dtype)
            joint = torch.stack([replace_agent_actions(batch.action, samples[:, j], vector=vector) for j in range(k)], 1)
            st = None if batch.state is None else batch.state.unsqueeze(-2)
            q = self._critic(self._cached_detached_value_params, st, obs_j.unsqueeze(-2), joint.flatten(1, 2))
            best, index = q.unflatten(1, (k, n)).max(1)  # [N, n]
            gain = (best - q_actor).clamp_min(0.0)
            pick = index.view(index.shape[0], 1, n, *([1] * vector)).expand(-1, 1, *loc.shape[1:])
            target = samples.gather(1, pick).squeeze(1)  # [N, n(, d)]
        err = (loc - target).pow(2)
        if vector:
            err = err.sum(-1)
        return masked_mean(gain * err, batch.mask), gain

    def _actor_loss(self, batch: EpisodeBatch, obs_j, loc, q_tot, b):
        mask = batch.mask
        if self.actor_update == "dpg":
            variants = replace_agent_actions(batch.action, loc, vector=batch.vector_actions)  # [N, n, n(, d)]
            st = None if batch.state is None else batch.state.unsqueeze(-2)
            q_i = self._critic(self._cached_detached_value_params, st, obs_j.unsqueeze(-2), variants)
            adv = q_i - b
            loss = -masked_mean(adv, mask)
        else:
            adv = q_tot.unsqueeze(-1) - b  # [E, T, n]
            weight = adv
            if self.normalize_advantage:
                weight = (adv - masked_mean(adv, mask)) / (masked_std(adv, mask) + 1e-8)
            log_prob = torch.distributions.Normal(loc, self.sigma).log_prob(batch.action)
            if batch.vector_actions:
                log_prob = log_prob.sum(-1)  # isotropic Gaussian over the d components
            loss = -masked_mean(log_prob * weight.detach(), mask)
        if self.action_penalty:
            loss = loss + self.action_penalty * masked_mean(loc.pow(2), mask)
        return loss, adv
