"""Shared parts of the episode-batch objectives (CoDe, Naive Default and the comparisons).

Batches are whole episodes ``[E, T]`` padded to ``T = max_steps``, with
``("collector", "mask")`` ``[E, T]`` marking the valid steps and one episode per row
(``is_init`` true at ``t = 0`` only). Everything here works on plain tensors with
``[E, T]`` leading dimensions except :class:`EpisodeLoss`, which reads the tensordict.

Counterfactual joint actions are encoded as a pair ``(action [*, n], mask [*, n])``: an
excluded agent has action 0 *and* mask bit 0, because 0 is also the real action
"straight ahead".

Actions are one scalar per agent (``[*, n]``, the swarm's heading change) or vectors of
``d`` components per agent (``[*, n, d]``, e.g. VMAS's 2-D forces; ``vector=True`` in the
helpers below). The mask always keeps one bit per agent, ``[*, n]``: a masked agent has
all ``d`` components 0 and mask bit 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from torch import nn
from tensordict.utils import NestedKey, unravel_key
from torchrl.modules import set_recurrent_mode
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators, _cache_values

__all__ = [
    "VALUE_LOSSES",
    "check_loss_args",
    "ActionSampler",
    "uniform_action_sampler",
    "epsilon_mixed_probs",
    "expand_mask",
    "masked_mean",
    "masked_std",
    "td_target",
    "td_lambda_targets",
    "pad_valid",
    "agent_features",
    "joint_observation",
    "replace_agent_actions",
    "default_action_variants",
    "other_agents_index",
    "coalition_counterfactuals",
    "EpisodeBatch",
    "EpisodeLoss",
]

#: ``sampler(shape, device, dtype) -> Tensor`` of actions drawn from the action space.
ActionSampler = Callable[[torch.Size, torch.device, torch.dtype], torch.Tensor]


def uniform_action_sampler(
    low: float | Sequence[float] | torch.Tensor = -1.0, high: float | Sequence[float] | torch.Tensor = 1.0
) -> ActionSampler:
    """Uniform sampler over the box ``[low, high]`` (uses the global torch RNG).

    ``low``/``high`` are floats, or per-component bounds ``[d]`` that broadcast over the
    last dimension of ``shape`` (``[*, n, J, K, d]`` for vector actions).
    """
    if not isinstance(low, (int, float)):
        low = torch.as_tensor(low, dtype=torch.float32)
    if not isinstance(high, (int, float)):
        high = torch.as_tensor(high, dtype=torch.float32)

    def sample(shape, device, dtype):
        lo = low.to(device, dtype) if isinstance(low, torch.Tensor) else low
        hi = high.to(device, dtype) if isinstance(high, torch.Tensor) else high
        return torch.rand(shape, device=device, dtype=dtype) * (hi - lo) + lo

    return sample


def epsilon_mixed_probs(logits: torch.Tensor, eps: torch.Tensor | float) -> torch.Tensor:
    """COMA's exploration policy ``(1 - eps) softmax(logits) + eps / U`` over the last dim.

    ``eps`` is a float or a tensor broadcastable to ``logits[..., :1]``. The collector's
    sampler and the on-policy loss both use it, so the loss evaluates the policy that acted.
    """
    probs = torch.softmax(logits, -1)
    return (1 - eps) * probs + eps / logits.shape[-1]


# ------------------------------------------------------------- arguments
VALUE_LOSSES = ("l2", "smooth_l1")


def check_loss_args(*, n_agents, gamma, action_penalty=0.0, value_loss="l2") -> None:
    """The constructor checks every episode loss shares, each a one-line ``ValueError``."""
    if not isinstance(n_agents, int) or n_agents < 1:
        raise ValueError(f"n_agents={n_agents!r} is invalid; allowed: an int >= 1")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma={gamma!r} is invalid; allowed: a float in [0, 1]")
    if action_penalty < 0.0:
        raise ValueError(f"action_penalty={action_penalty!r} is invalid; allowed: a float >= 0")
    if value_loss not in VALUE_LOSSES:
        raise ValueError(f"value_loss={value_loss!r} is invalid; allowed: {', '.join(VALUE_LOSSES)}")


# ---------------------------------------------------------------------- masking
def expand_mask(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Broadcasts a ``[E, T]`` (or ``[E, T, 1]``) mask to the shape of ``like`` ``[E, T, ...]``."""
    mask = mask.to(torch.bool)
    while mask.ndim > like.ndim and mask.shape[-1] == 1:
        mask = mask.squeeze(-1)
    mask = mask.reshape(*mask.shape, *([1] * (like.ndim - mask.ndim)))
    return mask.expand_as(like)


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``x`` over the positions where ``mask`` (broadcast over trailing dims) is true.

    Masked positions are *selected away* (``torch.where``), so non-finite padding does not
    leak into the value. Returns 0 when nothing is valid.
    """
    if mask is None:
        return x.mean()
    m = expand_mask(mask, x)
    return torch.where(m, x, torch.zeros_like(x)).sum() / m.sum().clamp_min(1)


def masked_std(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Population standard deviation of ``x`` over the valid positions."""
    if mask is None:
        return x.std(unbiased=False)
    mean = masked_mean(x, mask)
    return masked_mean((x - mean).pow(2), mask).sqrt()


# ----------------------------------------------------------------- TD targets
def td_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    next_value: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """One-step target ``y_t = r_t + gamma * (1 - terminated_t) * next_value_t`` (all ``[E, T]``).

    Truncation (time limit) is not termination: such steps bootstrap. Padding steps
    produce arbitrary values and must be masked by the caller.
    """
    not_term = (~terminated.to(torch.bool)).to(next_value.dtype)
    return reward + gamma * not_term * next_value


def td_lambda_targets(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    mask: torch.Tensor,
    next_value: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """TD(lambda) targets over padded episodes (one episode per row, ``[E, T]`` leading dims).

    ``G_t = r_t + gamma (1 - terminated_t) [(1 - lam) V_{t+1} + lam G_{t+1}]`` where
    ``V_{t+1} = next_value_t`` is the (target) value of the next step; at the last valid
    step of a row ``G_{t+1}`` is replaced by ``V_{t+1}`` (a truncated episode bootstraps,
    a terminated one does not). ``lam = 0`` gives :func:`td_target`, ``lam = 1`` the
    discounted return bootstrapped only at truncation. ``next_value`` may carry trailing
    dims (e.g. ``[E, T, n]``, one target per agent); ``reward``/``terminated``/``mask``
    broadcast over them. Padding steps produce zeros.
    """
    mask = expand_mask(mask, next_value)
    r = reward.reshape(*reward.shape, *([1] * (next_value.ndim - reward.ndim))).to(next_value.dtype)
    not_term = (~expand_mask(terminated, next_value)).to(next_value.dtype)
    T = next_value.shape[1]
    out = torch.zeros_like(next_value)
    g_next = torch.zeros_like(next_value[:, 0])
    for t in reversed(range(T)):
        cont = mask[:, t + 1] if t + 1 < T else torch.zeros_like(mask[:, t])
        boot = torch.where(cont, g_next, next_value[:, t])
        g = r[:, t] + gamma * not_term[:, t] * ((1 - lam) * next_value[:, t] + lam * boot)
        g = torch.where(mask[:, t], g, torch.zeros_like(g))
        out[:, t] = g
        g_next = g
    return out


def agent_features(
    observation: torch.Tensor,
    action: torch.Tensor,
    mask: torch.Tensor | None = None,
    state: torch.Tensor | None = None,
) -> torch.Tensor:
    """One row per agent for a per-agent critic module (e.g. TorchRL's ``MultiAgentMLP``).

    ``observation [*, n, D]``, ``action [*, n, d]``, optional ``mask [*, n]`` (a masked
    agent's action is zeroed and its mask bit 0) and ``state [*, S]``, broadcast over the
    leading dims -> ``[*, n, D + d (+ 1 with mask) (+ S with state)]``.
    """
    n = observation.shape[-2]
    parts = [observation, action]
    if mask is not None:
        mask = mask.to(action.dtype).unsqueeze(-1)
        parts = [observation, action * mask, mask]
    if state is not None:
        parts.append(state.unsqueeze(-2).expand(*state.shape[:-1], n, state.shape[-1]))
    lead = torch.broadcast_shapes(*(x.shape[:-2] for x in parts))
    return torch.cat([x.expand(*lead, n, x.shape[-1]) for x in parts], -1)


def pad_valid(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Inverse of :meth:`EpisodeBatch.valid`: ``[N, ...]`` -> ``[E, T, ...]``, zeros at padding."""
    out = values.new_zeros(*mask.shape, *values.shape[1:])
    out[mask.to(torch.bool)] = values
    return out


# ------------------------------------------------------------- critic inputs
def joint_observation(observation: torch.Tensor, n_lead: int) -> torch.Tensor:
    """``[*lead, n, *obs_shape]`` -> joint observation ``[*lead, n * obs_dim]`` (``n_lead`` = len(lead))."""
    return observation.reshape(*observation.shape[:n_lead], -1)


def replace_agent_actions(actions: torch.Tensor, new_actions: torch.Tensor, *, vector: bool = False) -> torch.Tensor:
    """Variant ``i`` is the joint action with ``a_i <- new_actions_i``, others unchanged.

    ``actions``, ``new_actions``: ``[*, n]`` -> ``[*, n (variant i), n]``, or with
    ``vector=True`` ``[*, n, d]`` -> ``[*, n (variant i), n, d]``. Gradients flow into
    ``new_actions_i`` only through variant ``i``.
    """
    if not vector:
        return replace_agent_actions(actions.unsqueeze(-1), new_actions.unsqueeze(-1), vector=True).squeeze(-1)
    n = actions.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=actions.device).unsqueeze(-1)  # [i, j, 1]
    return torch.where(eye, new_actions.unsqueeze(-3), actions.unsqueeze(-3))


def default_action_variants(
    actions: torch.Tensor, default: float = 0.0, *, vector: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Naive Default: variant ``i`` has ``a_i <- default``, nothing masked.

    ``actions [*, n]`` -> ``(actions [*, n, n], mask [*, n, n])``; with ``vector=True``
    ``actions [*, n, d]`` -> ``(actions [*, n, n, d], mask [*, n, n])``.
    """
    variants = replace_agent_actions(actions, torch.full_like(actions, default), vector=vector)
    mask_shape = variants.shape[:-1] if vector else variants.shape
    return variants, variants.new_ones(mask_shape)


def other_agents_index(n: int, device=None) -> torch.Tensor:
    """``[n, n - 1]`` long tensor: row ``i`` lists the agents ``j != i`` in increasing order."""
    idx = torch.arange(n, device=device)
    if n == 1:
        return idx.new_empty(1, 0)
    return torch.stack([torch.cat([idx[:i], idx[i + 1 :]]) for i in range(n)])


def coalition_counterfactuals(
    actions: torch.Tensor, samples: torch.Tensor, *, vector: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Counterfactual joint actions of the CoDe baseline (paper, Algorithm 2).

    For agent ``i``, coalition ``U^{-j}`` (``j != i``, the ``c``-th other agent of ``i``)
    and sample ``l``: the joint action with ``a_j`` masked out (action 0, mask bit 0) and
    ``a_i <- samples[..., i, c, l]``; the other actions are the replayed ones.

    Args:
        actions: replayed joint action ``[*, n]`` (``[*, n, d]`` with ``vector=True``).
        samples: ``[*, n, J, K]`` actions for agent ``i`` (``[*, n, J, K, d]`` with
            ``vector=True``), ``J = n - 1`` coalitions (``J = 1`` when ``n = 1``: the
            coalition is ``{i}`` itself, nothing masked).

    Returns:
        ``(actions, mask)``: ``[*, n, J, K, n]`` both (float mask, 1 = present); with
        ``vector=True`` actions ``[*, n, J, K, n, d]`` and mask ``[*, n, J, K, n]``.
    """
    n = actions.shape[-2] if vector else actions.shape[-1]
    J = max(n - 1, 1)
    if not vector:
        if samples.shape[-3:-1] != (n, J):
            raise ValueError(f"samples of shape {tuple(samples.shape)} do not end with [n={n}, J={J}, K]")
        cf, mask = coalition_counterfactuals(actions.unsqueeze(-1), samples.unsqueeze(-1), vector=True)
        return cf.squeeze(-1), mask
    d = actions.shape[-1]
    if samples.shape[-4:-2] != (n, J) or samples.shape[-1] != d:
        raise ValueError(f"samples of shape {tuple(samples.shape)} do not end with [n={n}, J={J}, K, d={d}]")
    dev = actions.device
    eye = torch.eye(n, dtype=torch.bool, device=dev)
    is_self = eye.reshape(n, 1, 1, n, 1)  # position i in variant (i, ., .)
    if n > 1:
        excluded = eye[other_agents_index(n, dev)].reshape(n, J, 1, n, 1)  # position j(i, c)
    else:
        excluded = torch.zeros(1, 1, 1, 1, 1, dtype=torch.bool, device=dev)
    base = actions.reshape(*actions.shape[:-2], 1, 1, 1, n, d)
    cf = torch.where(is_self, samples.unsqueeze(-2), torch.where(excluded, torch.zeros_like(base), base))
    mask = (~excluded[..., 0]).to(actions.dtype).expand(cf.shape[:-1])
    return cf, mask


# ------------------------------------------------------------- episode batch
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

    Value estimation: TD targets are computed here on the padded episodes
    (:func:`td_target`) rather than by a TorchRL value estimator, because those
    estimators assume a value network on flat per-step inputs and cannot run our
    per-agent recurrent actor over ``T + 1`` padded steps to produce the next joint
    action. Hence :meth:`make_value_estimator` only accepts ``TD0`` (optionally with a
    new ``gamma``).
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
        """Only ``TD0`` is supported (TD targets are built in the loss, see the class doc).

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
                f"{type(self).__name__} expects an episode batch {allowed}; got batch_size {tuple(tensordict.batch_size)}"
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
            raise ValueError(f"the batch has {batch.n_agents} agents but the loss was built with n_agents={self.n_agents}")
        return batch

    def compact_with_actor(self, batch: EpisodeBatch) -> tuple[EpisodeBatch, torch.Tensor, torch.Tensor]:
        """``(valid steps [N], π(τ_t) [N, n, ...], detached π(τ_{t+1}) [N, n, ...])``.

        The actor runs over the padded ``[E, T + 1]`` layout it needs; the critics then see
        only the ``N`` valid steps.
        """
        loc_all = self.actor_rollout(batch)
        loc, next_loc = batch.valid(loc_all[:, :-1]), batch.valid(loc_all[:, 1:]).detach()
        return batch.compact(), loc, next_loc

    def actor_outputs(self, batch: EpisodeBatch, out_key: NestedKey, params: TensorDictBase | None = None) -> torch.Tensor:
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

    def check_critic(self, critic: nn.Module) -> None:
        """Accept an ``nn.Module`` critic called with tensors, or (where the loss supports it)
        a ``TensorDictModule`` with one in_key and one out_key, TorchRL's convention: e.g.
        ``TensorDictModule(MultiAgentMLP(...), in_keys=["critic_in"], out_keys=["q"])``.

        The loss builds the critic's inputs itself (counterfactual and coalition joint
        actions have extra leading dimensions ``[*, n, J, K, ...]`` no tensordict of the data
        holds), so a ``TensorDictModule`` critic gets them as one per-agent tensor
        ``[*, n, F]`` (see ``td_critic_input``) and writes ``[*, n, 1]``.
        """
        from tensordict.nn import TensorDictModuleBase

        self.td_critic = isinstance(critic, TensorDictModuleBase)
        if not self.td_critic:
            return
        if self.td_critic_input is None:
            inner = getattr(critic, "module", None)
            hint = f" (its inner module, {type(inner).__name__}, may be passed if it has that signature)" if inner is not None else ""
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

    def _call_td_critic(self, features: torch.Tensor) -> torch.Tensor:
        """A ``TensorDictModule`` critic on per-agent features ``[*, n, F]`` -> ``[*, n, 1]``
        (call inside ``params.to_module(self.value_network)``)."""
        module = self.value_network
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
