"""Padded whole-episode batches and the loss base class that reads them.

Batches are whole episodes ``[E, T]`` padded to ``T = max_steps``, with
``("collector", "mask")`` marking the valid steps and one episode per row (``is_init``
true at ``t = 0`` only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.modules import set_recurrent_mode
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, _cache_values

from .ops import expand_mask, joint_observation

__all__ = ["EpisodeBatch", "EpisodeLoss"]


@dataclass
class EpisodeBatch:
    """Tensors of a padded episode batch, padding zeroed (``E`` episodes, ``T`` steps, ``n`` agents).

    ``observation``/``next_observation`` ``[E, T, n, *obs_shape]``; ``action`` ``[E, T, n]``
    (one scalar per agent) or ``[E, T, n, d]`` (``d > 1`` components per agent, see
    :attr:`vector_actions`); ``reward`` (team), ``terminated``, ``mask`` ``[E, T]``;
    ``state``/``next_state`` ``[E, T, S]`` or ``None``; ``agent_reward`` ``[E, T, n]`` when
    the data has one reward per agent (``reward`` is then their mean), else ``None``.
    """

    observation: torch.Tensor
    next_observation: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    terminated: torch.Tensor
    mask: torch.Tensor
    state: torch.Tensor | None
    next_state: torch.Tensor | None
    agent_reward: torch.Tensor | None = None

    @property
    def n_agents(self) -> int:
        return self.action.shape[self.mask.ndim]

    @property
    def vector_actions(self) -> bool:
        """Whether ``action`` carries a trailing component dimension ``d`` (``[*, n, d]``)."""
        return self.action.ndim > self.mask.ndim + 1

    @property
    def action_dim(self) -> int:
        """Components ``d`` per agent action (1 for scalar actions ``[*, n]``)."""
        return self.action.shape[-1] if self.vector_actions else 1

    def joint_observation(self) -> torch.Tensor:
        return joint_observation(self.observation, self.mask.ndim)

    def joint_next_observation(self) -> torch.Tensor:
        return joint_observation(self.next_observation, self.mask.ndim)

    def valid(self, x: torch.Tensor) -> torch.Tensor:
        """``[E, T, ...]`` -> ``[N, ...]``: only the valid steps, in order."""
        return x[self.mask]

    def compact(self) -> "EpisodeBatch":
        """The valid steps only, flattened to ``[N]`` (mask all true).

        Episodes end at different times, so most of a padded ``[E, max_steps]`` batch can
        be padding; critics then run on ``N`` rows instead of ``E * T``. The recurrent
        actor still needs the padded layout, so roll it out before compacting.
        """
        pick = lambda x: None if x is None else self.valid(x)  # noqa: E731
        return EpisodeBatch(
            observation=pick(self.observation),
            next_observation=pick(self.next_observation),
            action=pick(self.action),
            reward=pick(self.reward),
            terminated=pick(self.terminated),
            mask=torch.ones(int(self.mask.sum()), dtype=torch.bool, device=self.mask.device),
            state=pick(self.state),
            next_state=pick(self.next_state),
            agent_reward=pick(self.agent_reward),
        )


def _zero_padding(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = expand_mask(mask, x)
    return torch.where(m, x, torch.zeros_like(x))


class EpisodeLoss(LossModule):
    """Base class for losses trained on padded whole-episode batches ``[E, T]``.

    It owns the tensordict key contract (``_AcceptedKeys`` / ``set_keys``), the
    extraction of an :class:`EpisodeBatch` (padding zeroed so that it cannot influence
    values or gradients) and the recurrent actor rollout over ``T + 1`` observations
    ``[o_0, next.o_0, ..., next.o_{T-1}]``: output ``t < T`` is ``pi(tau_t)`` and output
    ``t + 1`` is the action at the next observation used in TD targets. This is exact for
    one-episode rows because the GRU is causal: padding after an episode's end never
    reaches its valid steps.

    The actor is called as a TorchRL module in recurrent mode on a fresh tensordict
    ``[E, T + 1]`` holding only ``observation`` and ``is_init`` (true at ``t = 0``), under
    the keys of this loss; so an actor must read those keys and write ``loc`` ``[.., n, 1]``
    (``[.., n, d]`` for ``d``-component actions).

    Value estimation: TorchRL's value estimators call a value network on the tensordict's
    per-step inputs; here the next joint action comes from the recurrent actor rolled out
    over the padded episode and enters a critic of the joint action. The losses therefore
    build their targets from TorchRL's functional estimators on tensors
    (:func:`~code_torchrl.losses.ops.td_target`). :meth:`make_value_estimator` accepts ``TD0``
    here (optionally with a new ``gamma``); MADDPG and CoDe also take ``TDLambda`` (lambda-returns
    along the replayed episode), COMA builds TD(lambda) itself (``td_lambda=``), MAPPO/IPPO use
    TorchRL's ``MAGAE``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``loss.set_keys(name=key)``).

        Attributes:
            observation: per-agent observation ``[E, T, n, ...]`` (also read under ``"next"``).
            action: replayed per-agent action ``[E, T, n, 1]`` (or ``[E, T, n, d]``).
            loc: key the actor writes its deterministic action to.
            state: global state ``[E, T, S]`` (also read under ``"next"``).
            reward: team reward, read under ``"next"``, ``[E, T, n, 1]`` or ``[E, T, 1]``.
            done: read under ``"next"``; only informative (``mask`` and ``terminated`` decide).
            terminated: read under ``"next"``, ``[E, T, 1]``; stops bootstrapping.
            mask: valid steps ``[E, T]``; if absent every step is valid.
            is_init: ``[E, T, 1]`` first step of an episode; only checked (one episode per row).

        ``mask`` and ``is_init`` are optional: ``set_keys(mask=None, is_init=None)`` declares
        data without them (they then leave :attr:`in_keys`); for the other keys ``None``
        restores the default, as in TorchRL.
        """

        observation: NestedKey = ("agents", "observation")
        action: NestedKey = ("agents", "action")
        loc: NestedKey = ("agents", "loc")
        state: NestedKey = "state"
        reward: NestedKey = ("agents", "reward")
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        mask: NestedKey = ("collector", "mask")
        is_init: NestedKey = "is_init"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0

    # registered by ``convert_to_functional`` (see :meth:`_init_actor_critic`)
    actor_network: nn.Module
    value_network: nn.Module
    actor_network_params: TensorDictParams
    value_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_value_network_params: TensorDictParams
    #: whether this loss reads ``state`` / ``("next", state)``
    uses_state: bool = True
    #: whether a flat ``[B]`` batch is taken as ``B`` one-step episodes (not for TD(lambda) over episodes)
    accepts_transitions: bool = True

    def __init__(self):
        super().__init__()
        self._in_keys = None

    # ------------------------------------------------------------------ keys
    OPTIONAL_KEYS = ("mask", "is_init")

    def set_keys(self, **kwargs) -> None:
        """TorchRL's ``set_keys``; ``None`` for an optional key (``mask``, ``is_init``) means "not in the data"."""
        absent = [name for name in self.OPTIONAL_KEYS if name in kwargs and kwargs[name] is None]
        super().set_keys(**{name: key for name, key in kwargs.items() if name not in absent})
        for name in absent:
            setattr(self.tensor_keys, name, None)
        self._in_keys = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None

    @property
    def in_keys(self):
        """The keys this loss reads, so ``td.select(*loss.in_keys)`` keeps everything it needs.

        ``done`` is never read (``terminated`` and ``mask`` decide). The optional ``mask``
        and ``is_init`` are listed unless set to ``None`` (``loss.set_keys(mask=None)`` for
        data without padding, e.g. flat ``[B]`` transitions: every step is then valid).
        """
        if self._in_keys is None:
            k = self.tensor_keys
            keys = [k.observation, k.action, k.mask, k.is_init,
                    ("next", *self._tuple(k.observation)),
                    ("next", *self._tuple(k.reward)),
                    ("next", *self._tuple(k.terminated))]
            if self.uses_state:
                keys += [k.state, ("next", *self._tuple(k.state))]
            keys += list(self._extra_in_keys())
            self._in_keys = [unravel_key(key) for key in keys if key is not None]
        return self._in_keys

    @in_keys.setter
    def in_keys(self, value):
        self._in_keys = value

    def _extra_in_keys(self):
        """Keys a subclass reads beyond the common ones (e.g. COMA's chosen bin)."""
        return ()

    @staticmethod
    def _tuple(key):
        key = unravel_key(key)
        return key if isinstance(key, tuple) else (key,)

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """``TD0`` (TD targets are built in the loss, see the class doc); subclasses may take more.

        ``make_value_estimator(gamma=0.95)`` changes the discount.
        """
        if value_type not in (None, ValueEstimators.TD0):
            raise NotImplementedError(
                f"value_type={value_type!r} is not supported by {type(self).__name__}; allowed: ValueEstimators.TD0 "
                "(built in). Why: the TD target needs the next joint action of the recurrent actor rolled out over "
                "the padded episode and a critic of the joint action, which TorchRL's value estimators (a value "
                "network on per-step inputs) cannot provide; ComaLoss builds TD(lambda) targets itself (td_lambda=)"
            )
        unknown = set(hyperparams) - {"gamma", "device"}
        if unknown:
            raise TypeError(f"unsupported value-estimator arguments {sorted(unknown)}; only 'gamma'")
        if "gamma" in hyperparams:
            self.gamma = float(hyperparams["gamma"])
        self.value_type = ValueEstimators.TD0
        return self

    # ----------------------------------------------------------------- batch
    def padded(self, tensordict: TensorDictBase, key: NestedKey, mask: torch.Tensor, nxt: bool = False) -> torch.Tensor:
        """``tensordict[key]`` (under ``"next"`` if ``nxt``) with the padding steps set to zero."""
        key = ("next", *self._tuple(key)) if nxt else key
        return _zero_padding(tensordict.get(key), mask)

    def episode_mask(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The valid-step mask ``[E, T]`` (all true if the batch has none or the mask key is ``None``)."""
        E, T = tensordict.batch_size
        mask = None if self.tensor_keys.mask is None else tensordict.get(self.tensor_keys.mask, None)
        if mask is None:
            return torch.ones(E, T, dtype=torch.bool, device=tensordict.device)
        return mask.to(torch.bool).reshape(E, T)

    def episode_batch(self, tensordict: TensorDictBase) -> EpisodeBatch:
        """Extracts the tensors of a ``[E, T]`` episode batch, padding set to zero.

        A flat ``[B]`` batch of transitions (what a plain ``ReplayBuffer.sample()`` gives)
        is taken as ``B`` one-step episodes ``[B, 1]``: exact for feed-forward actors; a
        recurrent actor then starts each transition from its initial state.

        ``("next", terminated)`` may be ``[E, T, 1]`` (the team's) or per agent
        ``[E, T, n, 1]`` (TorchRL's multi-agent layout): a step is terminal when every agent
        is terminated. The reward may be per agent ``[E, T, n, 1]``: these losses learn one
        team value, so per-agent rewards are averaged into the team reward (the swarm and
        VMAS's shared-reward scenarios give every agent the same value).
        """
        if tensordict.batch_dims == 1 and self.accepts_transitions:
            tensordict = tensordict.unsqueeze(1)
        if tensordict.batch_dims != 2:
            allowed = "[E, T] or flat transitions [B]" if self.accepts_transitions else "[E, T] of whole episodes"
            raise ValueError(
                f"{type(self).__name__} expects an episode batch {allowed}; "
                f"got batch_size {tuple(tensordict.batch_size)}"
            )
        k = self.tensor_keys
        E, T = tensordict.batch_size
        mask = self.episode_mask(tensordict)
        is_init = None if k.is_init is None else tensordict.get(k.is_init, None)
        if is_init is not None:
            later = is_init.to(torch.bool).reshape(E, T, -1)[:, 1:].any(-1) & mask[:, 1:]
            if bool(later.any()):
                raise ValueError(
                    f"'{k.is_init}' is true after t = 0 in a valid step: {type(self).__name__} needs one "
                    "episode per row (store whole episodes, e.g. padded [E, max_steps] rows)"
                )

        def get(key, nxt=False):
            return self.padded(tensordict, key, mask, nxt)

        action = get(k.action)  # [E, T, n, 1] -> [E, T, n]; [E, T, n, d > 1] stays
        if action.ndim == 4 and action.shape[-1] == 1:
            action = action.squeeze(-1)
        elif action.ndim not in (3, 4):
            raise ValueError(f"'{k.action}' of shape {tuple(action.shape)} is not [E, T, n] or [E, T, n, d]")
        reward = get(k.reward, nxt=True).reshape(E, T, -1)
        agent_reward = reward if reward.shape[-1] > 1 else None
        reward = reward.mean(-1)  # team reward: identical for all agents in the swarm
        terminated = tensordict.get(("next", *self._tuple(k.terminated))).reshape(E, T, -1).all(-1) & mask
        state = next_state = None
        if self.uses_state:
            state, next_state = get(k.state), get(k.state, nxt=True)
        return EpisodeBatch(
            observation=get(k.observation),
            next_observation=get(k.observation, nxt=True),
            action=action,
            reward=reward,
            terminated=terminated,
            mask=mask,
            state=state,
            next_state=next_state,
            agent_reward=agent_reward,
        )

    # ----------------------------------------------------------------- actor
    def actor_rollout(self, batch: EpisodeBatch, params: TensorDictBase | None = None) -> torch.Tensor:
        """Deterministic actor outputs over ``T + 1`` steps: ``[E, T + 1, n]`` (with gradient).

        Index ``t < T`` is ``pi(tau_t)``; index ``t + 1`` is the action at
        ``next.observation[t]``. Uses ``self.actor_network`` with ``self.actor_network_params``.
        For vector actions (``batch.vector_actions``) the output is ``[E, T + 1, n, d]``.
        """
        loc = self.actor_outputs(batch, self.tensor_keys.loc, params)
        E, T1, n = loc.shape[:3]
        d = math.prod(loc.shape[3:])
        if d != batch.action_dim:
            raise ValueError(
                f"the actor writes {loc.shape[-1]} values per agent to '{self.tensor_keys.loc}' but the replayed "
                f"actions have {batch.action_dim} components"
            )
        return loc.reshape(E, T1, n, d) if batch.vector_actions else loc.reshape(E, T1, n)

    def require_scalar_actions(self, batch: EpisodeBatch) -> None:
        """Raises a one-line error for vector actions ``[E, T, n, d > 1]``."""
        if batch.vector_actions:
            raise ValueError(
                f"{type(self).__name__} supports one scalar action per agent; got {batch.action_dim} components "
                "per agent (CoDeLoss and MADDPGLoss accept any action dimension)"
            )

    def checked_batch(self, tensordict: TensorDictBase, *, scalar_actions: bool = True) -> EpisodeBatch:
        """:meth:`episode_batch`, checked against this loss's agent count (and action shape)."""
        batch = self.episode_batch(tensordict)
        if scalar_actions:
            self.require_scalar_actions(batch)
        if batch.n_agents != self.n_agents:
            raise ValueError(f"the batch has {batch.n_agents} agents "
                             f"but the loss was built with n_agents={self.n_agents}")
        return batch

    def compact_with_actor(self, batch: EpisodeBatch) -> tuple[EpisodeBatch, torch.Tensor, torch.Tensor]:
        """``(valid steps [N], π(τ_t) [N, n, ...], detached π(τ_{t+1}) [N, n, ...])``.

        The actor runs over the padded ``[E, T + 1]`` layout it needs; the critics then see
        only the ``N`` valid steps.
        """
        loc_all = self.actor_rollout(batch)
        loc, next_loc = batch.valid(loc_all[:, :-1]), batch.valid(loc_all[:, 1:]).detach()
        return batch.compact(), loc, next_loc

    def actor_outputs(self, batch: EpisodeBatch, out_key: NestedKey,
                      params: TensorDictBase | None = None) -> torch.Tensor:
        """The actor's ``out_key`` over the ``T + 1`` observations, ``[E, T + 1, n, ...]``.

        The recurrent rollout of :meth:`actor_rollout` for actors writing more than one
        value per agent (e.g. the logits of a categorical actor). ``params`` defaults to
        the online actor parameters (pass the target ones for a target actor).
        """
        params = self.actor_network_params if params is None else params
        obs = torch.cat([batch.observation[:, :1], batch.next_observation], 1)
        E, T1 = obs.shape[:2]
        is_init = torch.zeros(E, T1, 1, dtype=torch.bool, device=obs.device)
        is_init[:, 0] = True
        k = self.tensor_keys
        init_key = k.is_init if k.is_init is not None else self.default_keys.is_init  # the actor still needs one
        td = TensorDict({k.observation: obs, init_key: is_init}, batch_size=[E, T1], device=obs.device)
        with set_recurrent_mode(True), params.to_module(self.actor_network, preserve_module_state=False):
            td = self.actor_network(td)
        return td.get(out_key)

    # ---------------------------------------------------------- actor + critic
    #: how the loss calls an ``nn.Module`` critic (named in the error for a critic it cannot call)
    critic_signature: str = "the tensor signature in the loss's docstring"
    #: what a ``TensorDictModule`` critic receives under its one in_key; ``None``: not supported
    td_critic_input: str | None = None
    #: whether the critic is a ``TensorDictModule`` (set by :meth:`check_critic`)
    td_critic: bool = False
    #: the per-agent input width that ``TensorDictModule`` critic declares (``None``: lazy or unknown)
    td_critic_width: int | None = None

    def check_critic(self, critic: nn.Module) -> None:
        """Accept an ``nn.Module`` critic called with tensors, or (where the loss supports it)
        a ``TensorDictModule`` with one in_key and one out_key, TorchRL's convention: e.g.
        ``TensorDictModule(MultiAgentMLP(...), in_keys=["critic_in"], out_keys=["q"])``.

        The loss builds the critic's inputs itself (counterfactual and coalition joint
        actions have extra leading dimensions ``[*, n, J, K, ...]`` no tensordict of the data
        holds), so a ``TensorDictModule`` critic gets them as one per-agent tensor
        ``[*, n, F]`` (see ``td_critic_input``) and writes ``[*, n, 1]``.
        """
        self.td_critic = isinstance(critic, TensorDictModuleBase)
        if not self.td_critic:
            return
        if self.td_critic_input is None:
            inner = getattr(critic, "module", None)
            hint = (f" (its inner module, {type(inner).__name__}, may be passed if it has that signature)"
                    if inner is not None else "")
            raise TypeError(
                f"{type(self).__name__}: the critic is a TensorDictModule ({type(critic).__name__}); allowed: an "
                f"nn.Module called with tensors, {self.critic_signature}{hint}"
            )
        if len(critic.in_keys) != 1 or len(critic.out_keys) < 1:
            raise TypeError(
                f"{type(self).__name__}: a TensorDictModule critic needs exactly one in_key (it receives "
                f"{self.td_critic_input}) and an out_key for [*, n, 1]; got in_keys={list(critic.in_keys)}, "
                f"out_keys={list(critic.out_keys)}"
            )
        self.td_critic_width = declared_input_width(critic.module if hasattr(critic, "module") else critic)

    def _call_td_critic(self, features: torch.Tensor) -> torch.Tensor:
        """A ``TensorDictModule`` critic on per-agent features ``[*, n, F]`` -> ``[*, n, 1]``
        (call inside ``params.to_module(self.value_network)``)."""
        module = self.value_network
        width = features.shape[-1]
        if self.td_critic_width is not None and self.td_critic_width != width:
            # checked here, where F is first known: torch's own error names matrix shapes, not the contract
            raise ValueError(
                f"{type(self).__name__}: the TensorDictModule critic takes per-agent inputs of width "
                f"{self.td_critic_width}, but the loss hands it width {width}; allowed: a critic built for "
                f"{width} inputs per agent, {self.td_critic_input}"
            )
        td = TensorDict({module.in_keys[0]: features}, batch_size=[], device=features.device)
        return module(td).get(module.out_keys[0])

    def _init_actor_critic(self, actor: nn.Module, critic: nn.Module, separate_losses: bool = False) -> None:
        """Registers ``actor_network`` (no target) and ``value_network`` with target parameters.

        ``torchrl.objectives.SoftUpdate`` / ``HardUpdate`` then update exactly the target
        critic. With ``separate_losses`` parameters shared by both are trained by the
        actor loss only.
        """
        self.check_critic(critic)
        self.convert_to_functional(actor, "actor_network", create_target_params=False)
        policy_params = list(actor.parameters()) if separate_losses else None
        self.convert_to_functional(critic, "value_network", create_target_params=True, compare_against=policy_params)

    @property
    @_cache_values
    def _cached_detached_value_params(self):
        return self.value_network_params.detach()

    def _call_critic(self, params: TensorDictBase, *inputs):
        """``value_network(*inputs)`` evaluated with ``params`` (online, detached or target)."""
        with params.to_module(self.value_network, preserve_module_state=False):
            return self.value_network(*inputs)


def declared_input_width(module: nn.Module) -> int | None:
    """The per-agent input width a critic module was built for: a ``MultiAgentMLP``'s
    ``n_agent_inputs``, else the first ``nn.Linear``'s ``in_features``; ``None`` when lazy or unknown."""
    width = getattr(module, "n_agent_inputs", None)
    if isinstance(width, int):
        return width
    for sub in module.modules():
        if isinstance(sub, nn.Linear) and not isinstance(sub, nn.modules.lazy.LazyModuleMixin):
            return sub.in_features
    return None
