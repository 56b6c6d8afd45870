"""Per-agent critics ``Q_i(o_i, a_i)`` with the shared deterministic actor (VDN and IQL).

The two comparison algorithms differ only in how the per-agent values meet the team
reward, so they share this one implementation and set ``mixer``:

* ``"vdn"`` (:class:`~code_torchrl.losses.VDNLoss`, FACMAC's "vdn" mixer for continuous
  actions): ``Q_tot = sum_i Q_i`` is regressed on the team reward;
* ``None`` (:class:`~code_torchrl.losses.IQLLoss`, independent DDPG learners): every
  ``Q_i`` is regressed on the team reward on its own.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.modules import VDNMixer
from torchrl.objectives.utils import distance_loss

from .episode import EpisodeLoss
from .ops import agent_features, check_loss_args, td_target

__all__ = ["AgentQLoss"]

_MIXERS = ("vdn", None)


class AgentQLoss(EpisodeLoss):
    """Deterministic policy gradient through per-agent critics, with or without a sum mixer.

    Critic: ``Q_i = critic(o_i, a_i)`` for the replayed ``a_i`` (e.g.
    :class:`code_torchrl.models.AgentCritic`, parameters shared by the agents, with an agent
    id). Next values come from the *target* critic at the current actor's next actions
    ``mu(o_{t+1})`` (no target actor, as in the CoDe framework):

    * ``mixer="vdn"``: ``y_t = r_t + gamma (1 - terminated_t) sum_i Qbar_i(o'_i, mu_i(o'_i))``,
      ``loss_value = mean_t (sum_i Q_i - y_t)^2``;
      ``loss_actor = -mean_t sum_i Q_i(o_i, mu_i(o_i))``;
    * ``mixer=None``: ``y_{t,i} = r_t + gamma (1 - terminated_t) Qbar_i(o'_i, mu_i(o'_i))``,
      ``loss_value = mean_{t,i} (Q_i - y_{t,i})^2``;
      ``loss_actor = -mean_{t,i} Q_i(o_i, mu_i(o_i))``.

    ``action_penalty * mean(mu^2)`` is added to ``loss_actor`` (FACMAC: ``1e-3``). The
    actor loss uses detached critic parameters and the value loss detached actions, so
    neither loss writes gradients into the other network; ``SoftUpdate(loss, tau)``
    updates the target critic only.

    Args:
        actor: recurrent policy (``GRUActor``), called in recurrent mode over ``[E, T + 1]``.
        critic: ``critic(observation [*, n, D], action [*, n]) -> [*, n]``.

    Keyword Args:
        n_agents, gamma, action_penalty, value_loss (``"l2"`` | ``"smooth_l1"``),
        separate_losses: as in :class:`~code_torchrl.losses.CoDeLoss`.
        agent_rewards: with ``mixer=None`` (independent learners), regress each ``Q_i`` on
            agent ``i``'s own reward ``r_{t,i}`` (data ``[E, T, n, 1]``) instead of the team
            reward (the mean of the agents' rewards, the default). VDN's sum of ``Q_i``
            regresses on the team reward, so it has no per-agent variant.

    Output keys: ``loss_actor``, ``loss_value`` and detached diagnostics ``q_tot`` (mean
    ``sum_i Q_i``), ``q_agent`` (mean ``Q_i``), ``td_error`` (mean ``|TD error|``).
    """

    out_keys = ["loss_actor", "loss_value", "q_tot", "q_agent", "td_error"]
    critic_signature = "critic(observation [*, n, D], action [*, n]) -> [*, n]"
    td_critic_input = ("[*, n, D + d]: each agent's own observation and action; its [*, n, 1] output is Q_i, so a "
                       "decentralised MultiAgentMLP(D + d, 1, n, centralized=False) fits (any action dimension d)")
    #: per-agent critics see no global state
    uses_state = False

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        *,
        n_agents: int,
        mixer: str | None = "vdn",
        gamma: float = 0.99,
        action_penalty: float = 1e-3,
        value_loss: str = "l2",
        separate_losses: bool = False,
        agent_rewards: bool = False,
    ):
        if mixer not in _MIXERS:
            raise ValueError(f"mixer={mixer!r} is invalid; allowed: 'vdn' or None")
        if agent_rewards and mixer is not None:
            raise ValueError(f"agent_rewards=True is invalid with mixer={mixer!r} "
                             "(its sum of Q_i regresses on the team reward); allowed: mixer=None, independent learners")
        check_loss_args(n_agents=n_agents, gamma=gamma, action_penalty=action_penalty, value_loss=value_loss)
        super().__init__()
        self.n_agents = n_agents
        self.mixer = mixer
        self.gamma = float(gamma)
        self.action_penalty = float(action_penalty)
        self.value_loss_type = value_loss
        self.agent_rewards = bool(agent_rewards)
        # TorchRL's VDN mixer (a sum over the agents), no parameters
        self.vdn = VDNMixer(n_agents, device="cpu") if mixer == "vdn" else None
        self._init_actor_critic(actor, critic, separate_losses)

    def _mixed(self, q: torch.Tensor) -> torch.Tensor:
        """``Q_tot [*]`` of per-agent values ``q [*, n]`` through the VDN mixer."""
        return self.vdn(q.unsqueeze(-1)).squeeze(-1)

    def agent_values(self, params, observation: torch.Tensor, action: torch.Tensor,
                     vector: bool = False) -> torch.Tensor:
        """``Q_i(o_i, a_i)`` ``[*, n]`` for ``observation [*, n, *obs_shape]`` and ``action [*, n]``
        (``[*, n, d]`` with ``vector``, for a ``TensorDictModule`` critic)."""
        if self.td_critic:
            act = action if vector else action.unsqueeze(-1)
            obs = observation.reshape(*act.shape[:-1], -1)
            with params.to_module(self.value_network, preserve_module_state=False):
                return self._call_td_critic(agent_features(obs, act)).squeeze(-1)
        obs = observation.reshape(*action.shape, -1)
        return self._call_critic(params, obs, action)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        # [N] valid steps; a TensorDictModule critic takes actions of any dimension d
        batch, loc, next_loc = self.compact_with_actor(
            self.checked_batch(tensordict, scalar_actions=not self.td_critic))

        vec = batch.vector_actions
        q = self.agent_values(self.value_network_params, batch.observation, batch.action, vec)  # [N, n]
        with torch.no_grad():
            q_next = self.agent_values(self.target_value_network_params, batch.next_observation, next_loc, vec)
        q_pi = self.agent_values(self._cached_detached_value_params, batch.observation, loc, vec)

        if self.mixer == "vdn":
            pred = self._mixed(q)
            y = td_target(batch.reward, batch.terminated, self._mixed(q_next), self.gamma)
            loss_actor = -self._mixed(q_pi).mean()
        else:
            pred = q
            reward = batch.reward.unsqueeze(-1)
            if self.agent_rewards:
                if batch.agent_reward is None or batch.agent_reward.shape[-1] != self.n_agents:
                    raise ValueError(f"agent_rewards=True needs one reward per agent [E, T, n={self.n_agents}, 1] "
                                     f"under ('next', {self.tensor_keys.reward!r}); the batch has one per step")
                reward = batch.agent_reward
            y = td_target(reward, batch.terminated.unsqueeze(-1), q_next, self.gamma)
            loss_actor = -q_pi.mean()
        loss_value = distance_loss(pred, y, self.value_loss_type).mean()
        if self.action_penalty:
            loss_actor = loss_actor + self.action_penalty * loc.pow(2).mean()
        with torch.no_grad():
            out = {
                "q_tot": q.sum(-1).mean(),
                "q_agent": q.mean(),
                "td_error": (pred - y).abs().mean(),
            }
        return TensorDict({"loss_actor": loss_actor, "loss_value": loss_value, **out}, batch_size=[])
