"""Tensor helpers of the episode-batch objectives: masks, TD targets, counterfactual joint actions.

Everything works on plain tensors with ``[E, T]`` (padded episodes) or ``[N]`` (valid
steps) leading dimensions. A counterfactual joint action is a pair ``(action, mask)``:
an excluded agent has action 0 *and* mask bit 0, since 0 is also the real action
"straight ahead". Actions are one scalar per agent ``[*, n]`` or ``d`` components
``[*, n, d]`` (``vector=True``); the mask keeps one bit per agent.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torchrl.objectives.value.functional import td0_return_estimate

__all__ = [
    "VALUE_LOSSES",
    "check_loss_args",
    "epsilon_mixed_probs",
    "ActionSampler",
    "uniform_action_sampler",
    "expand_mask",
    "masked_mean",
    "masked_std",
    "td_target",
    "td_lambda_targets",
    "pad_valid",
    "agent_features",
    "joint_observation",
    "replace_agent_actions",
    "mask_agent_actions",
    "default_action_variants",
    "other_agents_index",
    "coalition_counterfactuals",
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
    """One-step target ``y_t = r_t + gamma * (1 - terminated_t) * next_value_t``: TorchRL's
    ``td0_return_estimate`` with ``reward`` and ``terminated`` broadcast to ``next_value``.

    Truncation (time limit) is not termination: such steps bootstrap. Padding steps
    produce arbitrary values and must be masked by the caller.
    """
    reward = reward.expand_as(next_value)
    terminated = terminated.to(torch.bool).expand_as(next_value)
    return td0_return_estimate(gamma, next_value, reward, terminated)


def td_lambda_targets(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    mask: torch.Tensor,
    next_value: torch.Tensor,
    gamma: float,
    lam: float,
) -> torch.Tensor:
    """TD(lambda) targets over padded episodes (one episode per row, ``[E, T]`` leading dims).

    ``G_t = r_t + gamma (1 - terminated_t) [(1 - lam) V_{t+1} + lam G_{t+1}]``, ``G_{t+1}``
    replaced by ``V_{t+1} = next_value_t`` at a row's last valid step (a truncated episode
    bootstraps, a terminated one does not). ``next_value`` may carry trailing dims (one
    target per agent); padding steps give zeros.

    Not TorchRL's ``td_lambda_return_estimate`` (the same recursion with ``done`` for the
    row ends): it computes ``1 - lambda`` in float32, which rounds otherwise than this
    float64 constant and would change every target trained with so far by an ulp.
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


def mask_agent_actions(actions: torch.Tensor, present: torch.Tensor, *, vector: bool = False) -> torch.Tensor:
    """The joint action with every agent whose ``present`` bit is 0 masked out (its action 0).

    ``actions [*, n]`` (``[*, n, d]`` with ``vector=True``), ``present [*, n]`` (float or
    bool, broadcast against ``actions``); pass ``present`` beside the result as the critic's
    mask, since a zero action alone is the real action "straight ahead".
    """
    present = present.to(actions.dtype)
    return actions * (present.unsqueeze(-1) if vector else present)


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


def epsilon_mixed_probs(logits: torch.Tensor, eps: torch.Tensor | float) -> torch.Tensor:
    """The epsilon-mixed categorical policy ``(1 - eps) softmax(logits) + eps / U`` over the last dim.

    What :class:`~code_torchrl.losses.ComaLoss` evaluates as the policy that acted; a collector
    must sample from the same (``code_torchrl.models.CategoricalExploration`` does, checked by
    ``tests/test_import_graph.py``: the networks and the objectives share no code). ``eps`` is a
    float or a tensor broadcastable to ``logits[..., :1]``.
    """
    probs = torch.softmax(logits, -1)
    return (1 - eps) * probs + eps / logits.shape[-1]
