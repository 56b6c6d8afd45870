"""PPO's clipped objective for the shared recurrent actor on padded whole episodes (MAPPO, IPPO).

TorchRL's :class:`~torchrl.objectives.multiagent.MAPPOLoss` (a
:class:`~torchrl.objectives.ClipPPOLoss`) computes the clipped surrogate, the entropy bonus
and the value loss, masked by ``("collector", "mask")``; TorchRL's
:class:`~torchrl.objectives.value.MultiAgentGAE` computes the advantages and value targets,
broadcasting the team's ``done``/``terminated`` over the UAVs. Written here, each for the
reason given where it is: the actor's log-probabilities (the GRU rolled over whole episodes),
the advantage standardisation (over the valid steps only) and the masked diagnostics.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import distributions as D
from torch import nn
from torchrl.modules import set_recurrent_mode
from torchrl.objectives.multiagent import MAPPOLoss
from torchrl.objectives.utils import ValueEstimators

from .ops import check_loss_args

__all__ = ["EpisodePPOLoss"]

MASK_KEY = ("collector", "mask")


class EpisodePPOLoss(MAPPOLoss):
    """Clipped PPO with the recurrent actor ``loc = π(τ_i)`` and the Gaussian ``N(loc, σ²)`` of ``sampler``.

    ``sampler``: any module whose ``std`` ``[d]`` is the Gaussian's standard deviation (a tensor
    of learned parameters, trained with the actor), e.g. ``code_torchrl.models.GaussianSampler``,
    the collector's; it becomes a submodule, so the loss's state dict saves it.

    The data is a batch of padded episodes ``[E, T]`` (one episode per row, as the collector
    yields them), with ``("agents", "action")`` the sample the policy drew. :meth:`prepare`
    adds what the update reads, once per collected batch and before the first gradient step:
    the log-probabilities of the stored actions under the policy (the behaviour policy, since
    nothing has changed it since it acted), the GAE advantages ``[E, T, n, 1]`` (standardised
    over the valid steps) and the value targets. :meth:`forward` prepares a batch that lacks
    them, so one call on a fresh batch also works.

    The critic is a ``TensorDictModule`` writing ``("agents", "state_value")`` ``[*, n, 1]``
    from the data's keys: a centralised team value repeated per agent (MAPPO,
    :class:`~code_torchrl.models.StateValueCritic`) or each agent's own (IPPO,
    :class:`~code_torchrl.models.AgentValueCritic`). The reward is ``("agents", "reward")``
    (the swarm's team reward, the same for every UAV).

    Output keys: ``loss_actor`` (clipped surrogate minus the entropy bonus), ``loss_value``
    (``value_coef`` times the squared error) and detached ``entropy``, ``policy_std``,
    ``clip_fraction`` and ``kl_approx`` (over the valid steps).
    """

    def __init__(
        self,
        actor: nn.Module,
        critic: TensorDictModule,
        sampler: nn.Module,
        *,
        n_agents: int,
        gamma: float = 0.99,
        lmbda: float = 0.95,
        clip_epsilon: float = 0.2,
        entropy_coef: float = 0.01,
        value_coef: float = 0.5,
        normalize_advantage: bool = True,
    ):
        check_loss_args(n_agents=n_agents, gamma=gamma)
        for name, value, ok, allowed in (("lmbda", lmbda, 0.0 <= lmbda <= 1.0, "a float in [0, 1]"),
                                         ("clip_epsilon", clip_epsilon, 0.0 < clip_epsilon < 1.0, "a float in (0, 1)"),
                                         ("entropy_coef", entropy_coef, entropy_coef >= 0.0, "a float >= 0"),
                                         ("value_coef", value_coef, value_coef > 0.0, "a float > 0")):
            if not ok:
                raise ValueError(f"{name}={value!r} is invalid; allowed: {allowed}")
        # TorchRL's standardisation would count the padding steps: done by hand in prepare()
        super().__init__(actor, critic, entropy_coeff=entropy_coef, critic_coeff=value_coef, normalize_advantage=False,
                         clip_epsilon=clip_epsilon, loss_critic_type="l2", log_explained_variance=False)
        self.n_agents = int(n_agents)
        self.sampler = sampler  # holds the learned log-std; a submodule, so the loss's state dict saves it
        self.normalize_batch_advantage = bool(normalize_advantage)
        self.set_keys(action=("agents", "action"), sample_log_prob=("agents", "sample_log_prob"),
                      value=("agents", "state_value"), advantage=("agents", "advantage"),
                      value_target=("agents", "value_target"), reward=("agents", "reward"))
        self.make_value_estimator(ValueEstimators.MAGAE, gamma=gamma, lmbda=lmbda)
        self._seen_log_weight: torch.Tensor | None = None

    # the project's learners read their critic as value_network (TorchRL's PPO calls it critic_network)
    @property
    def value_network(self) -> nn.Module:
        return self.critic_network

    @property
    def value_network_params(self):
        return self.critic_network_params

    # ------------------------------------------------------------------ policy
    def distribution(self, loc: torch.Tensor) -> D.Distribution:
        """The policy at ``loc [*, n, d]``: ``N(loc, σ²)`` per component, one log-prob per agent ``[*, n]``."""
        return D.Independent(D.Normal(loc, self.sampler.std.expand_as(loc)), 1)

    def actor_loc(self, tensordict: TensorDictBase, params=None) -> torch.Tensor:
        """``loc`` ``[E, T, n, d]``: the actor rolled over each padded episode from a fresh state at ``t = 0``.

        By hand because the actor is a GRU over the episode: TorchRL's PPO calls its policy on
        the batch's per-step entries, where this actor would take each step from the hidden
        state the collector stored instead of rolling its own. The GRU is causal, so the
        padding after an episode's end never reaches its valid steps.
        """
        if tensordict.batch_dims != 2:
            raise ValueError(f"{type(self).__name__} expects a batch of padded episodes [E, T]; got batch_size "
                             f"{tuple(tensordict.batch_size)}")
        actor = self.actor_network
        E, T = tensordict.batch_size
        is_init = torch.zeros(E, T, 1, dtype=torch.bool, device=tensordict.device)
        is_init[:, 0] = True
        stored = tensordict.get(actor.is_init_key, None)
        if stored is not None and bool((stored.reshape(E, T, -1)[:, 1:].any(-1) & self._mask(tensordict)[:, 1:]).any()):
            raise ValueError(f"'{actor.is_init_key}' is true after t = 0 in a valid step: "
                             f"{type(self).__name__} needs one episode per row (the collector's padded trajectories)")
        fresh = TensorDict({actor.observation_key: tensordict.get(actor.observation_key), actor.is_init_key: is_init},
                           batch_size=[E, T], device=tensordict.device)
        params = self.actor_network_params if params is None else params
        with set_recurrent_mode(True), params.to_module(actor, preserve_module_state=False):
            fresh = actor(fresh)
        return fresh.get(actor.out_key)

    def _get_cur_log_prob(self, tensordict: TensorDictBase, params=None):
        # TorchRL's PPO asks for this override when the policy is not a probabilistic tensordict
        # module: here the log-std lives in the sampler, outside the actor, so that a checkpoint's
        # actor is the bare deterministic one load_actor rebuilds
        dist = self.distribution(self.actor_loc(tensordict, params))
        return dist.log_prob(tensordict.get(self.tensor_keys.action)), dist, False

    def _log_weight(self, tensordict: TensorDictBase, adv_shape: torch.Size):
        out = super()._log_weight(tensordict, adv_shape)
        self._seen_log_weight = out[0].detach()  # for the diagnostics over the valid steps (forward)
        return out

    # ------------------------------------------------------------------ data
    def _mask(self, tensordict: TensorDictBase) -> torch.Tensor:
        mask = tensordict.get(MASK_KEY, None)
        if mask is None:
            return torch.ones(tensordict.batch_size, dtype=torch.bool, device=tensordict.device)
        return mask.to(torch.bool).reshape(tensordict.batch_size)

    @torch.no_grad()
    def prepare(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, dict[str, float]]:
        """``(batch with old log-probs, advantages and value targets, diagnostics)`` of a fresh batch.

        The old log-probabilities are those of the stored actions under the current policy:
        computed here rather than by the sampler because the shield (``train.shield``) may
        replace the action the policy drew, and the ratio must score the action stored. The
        diagnostics are the critic's explained variance on the batch and the return's mean.
        """
        td = tensordict.clone(False)
        log_prob, _, _ = self._get_cur_log_prob(td)
        td.set(self.tensor_keys.sample_log_prob, log_prob)
        self.value_estimator(td, params=self._cached_critic_network_params_detached,
                             target_params=self.target_critic_network_params)
        k = self.tensor_keys
        advantage, value, target = td.get(k.advantage), td.get(k.value), td.get(k.value_target)
        mask = self._mask(td).reshape(*td.batch_size, *([1] * (advantage.ndim - 2))).expand_as(advantage)
        if self.normalize_batch_advantage:
            valid = advantage[mask]
            advantage = (advantage - valid.mean()) / valid.std(unbiased=False).clamp_min(1e-6)
        td.set(k.advantage, torch.where(mask, advantage, torch.zeros_like(advantage)))
        residual, returns = (target - value)[mask], target[mask]
        explained = 1.0 - residual.var(unbiased=False) / returns.var(unbiased=False).clamp_min(1e-8)
        return td, {"explained_variance": float(explained), "value_target": float(returns.mean())}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if tensordict.get(self.tensor_keys.advantage, None) is None:
            tensordict, _ = self.prepare(tensordict)
        out = super().forward(tensordict)
        log_weight, self._seen_log_weight = self._seen_log_weight, None
        mask = self._mask(tensordict).reshape(*tensordict.batch_size, 1, 1).expand_as(log_weight)
        lw = log_weight[mask]
        low, high = math.log1p(-float(self.clip_epsilon)), math.log1p(float(self.clip_epsilon))
        std = self.sampler.std.detach()
        return TensorDict({
            "loss_actor": out["loss_objective"] + out["loss_entropy"],
            "loss_value": out["loss_critic"],
            # the Gaussian's entropy is the same at every step: its log-std is state-independent
            "entropy": (0.5 * math.log(2 * math.pi * math.e) + std.log()).sum(),
            "policy_std": std.mean(),
            "clip_fraction": ((lw < low) | (lw > high)).float().mean(),
            # KL(old || new) by Schulman's low-variance estimator (ratio - 1) - log ratio, never negative
            "kl_approx": (lw.exp() - 1 - lw).mean(),
        }, batch_size=[])
