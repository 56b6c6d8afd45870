"""Exploration around the deterministic actor, and the policies built from actor + exploration."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

from .actors import CategoricalGRUActor, GRUActor

__all__ = [
    "AnnealedEpsilon",
    "EpsilonMixExploration",
    "CategoricalExploration",
    "GaussianSampler",
    "epsilon_mixed_probs",
    "make_policy",
]


def epsilon_mixed_probs(logits: torch.Tensor, eps: torch.Tensor | float) -> torch.Tensor:
    """COMA's exploration policy ``(1 - eps) softmax(logits) + eps / U`` over the last dim.

    ``eps`` is a float or a tensor broadcastable to ``logits[..., :1]``. The collector's
    sampler and the on-policy loss both use it, so the loss evaluates the policy that acted.
    """
    probs = torch.softmax(logits, -1)
    return (1 - eps) * probs + eps / logits.shape[-1]


def _explores() -> bool:
    """Noise only under exploration type ``RANDOM`` or unset (TorchRL collectors)."""
    etype = exploration_type()
    return etype is None or etype == ExplorationType.RANDOM


class AnnealedEpsilon(TensorDictModuleBase):
    """``eps`` annealed exponentially from ``eps_init`` to ``eps_end`` over ``annealing_episodes``
    calls of :meth:`step` (once per finished episode; ``step(k)`` for ``k``), saved in the state dict."""

    def __init__(self, *, eps_init: float, eps_end: float, annealing_episodes: int):
        super().__init__()
        if not 0.0 < eps_end <= eps_init <= 1.0:
            raise ValueError(f"eps_init={eps_init!r}, eps_end={eps_end!r} are invalid; "
                             "need 0 < eps_end <= eps_init <= 1")
        if annealing_episodes < 1:
            raise ValueError(f"annealing_episodes={annealing_episodes!r} is invalid; need an int >= 1")
        self.eps_init, self.eps_end = float(eps_init), float(eps_end)
        self.annealing_episodes = int(annealing_episodes)
        self.register_buffer("eps", torch.tensor(self.eps_init))
        self.register_buffer("episodes", torch.tensor(0, dtype=torch.long))

    def step(self, episodes: int = 1) -> None:
        self.episodes += int(episodes)
        frac = min(int(self.episodes) / self.annealing_episodes, 1.0)
        self.eps.fill_(self.eps_init * (self.eps_end / self.eps_init) ** frac)


class EpsilonMixExploration(AnnealedEpsilon):
    """The paper's exploration ``a = pi(o) * (1 - eps) + N * eps``, ``N ~ Normal(0, noise_std^2)``.

    Reads ``loc_key``, writes ``action_key`` clipped to ``[low, high]``; without noise
    (the deterministic action) under any exploration type but ``RANDOM``.

    ``agent_fraction < 1``, for large swarms whose members otherwise collide with each other
    under independent per-step noise before they meet an obstacle (off by default, and then
    the module draws exactly what it always drew): at the start of each episode
    (``is_init_key`` true) every UAV of that environment is chosen to explore with this
    probability; the others fly ``pi(o)`` unchanged for the whole episode. The choice is kept
    per environment between calls (one collector's batch of environments); a tensordict
    without ``is_init_key`` (or of another batch shape) starts every row afresh.
    """

    def __init__(
        self,
        *,
        eps_init: float = 1.0,
        eps_end: float = 0.1,
        annealing_episodes: int = 12_000,
        noise_std: float = 1.0,
        agent_fraction: float = 1.0,
        loc_key: NestedKey = ("agents", "loc"),
        action_key: NestedKey = ("agents", "action"),
        is_init_key: NestedKey = "is_init",
        low: float = -1.0,
        high: float = 1.0,
    ):
        super().__init__(eps_init=eps_init, eps_end=eps_end, annealing_episodes=annealing_episodes)
        if not 0.0 < agent_fraction <= 1.0:
            raise ValueError(f"agent_fraction={agent_fraction!r} is invalid; allowed: a float in (0, 1]")
        self.loc_key = unravel_key(loc_key)
        self.action_key = unravel_key(action_key)
        self.is_init_key = unravel_key(is_init_key)
        self.in_keys = [self.loc_key]
        self.out_keys = [self.action_key]
        self.noise_std, self.low, self.high = float(noise_std), float(low), float(high)
        self.agent_fraction = float(agent_fraction)
        self._explorers: torch.Tensor | None = None  # the UAVs exploring this episode (agent_fraction < 1)

    def _episode_starts(self, tensordict: TensorDictBase, loc: torch.Tensor) -> torch.Tensor:
        """``[*B, 1, 1]``: true where an environment begins an episode (everywhere without ``is_init_key``)."""
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is None:
            return torch.ones((*loc.shape[:-2], 1, 1), dtype=torch.bool, device=loc.device)
        return is_init.to(torch.bool).reshape(*loc.shape[:-2], -1)[..., :1].unsqueeze(-1)

    @staticmethod
    def _stale(state: torch.Tensor | None, loc: torch.Tensor) -> bool:
        """Whether the kept state belongs to no environment of this batch (none yet, or another batch shape)."""
        return state is None or state.shape != loc.shape

    def _explorer_mask(self, tensordict: TensorDictBase, loc: torch.Tensor) -> torch.Tensor:
        drawn = (torch.rand(loc.shape[:-1], device=loc.device).unsqueeze(-1) < self.agent_fraction).expand_as(loc)
        if not self._stale(self._explorers, loc):
            drawn = torch.where(self._episode_starts(tensordict, loc), drawn, self._explorers)
        self._explorers = drawn
        return drawn

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc = tensordict.get(self.loc_key)
        if _explores():
            noise = torch.randn_like(loc) * self.noise_std
            action = loc * (1 - self.eps) + noise * self.eps
            if self.agent_fraction < 1.0:
                action = torch.where(self._explorer_mask(tensordict, loc), action, loc)
            action = action.clamp(self.low, self.high)
        else:
            action = loc
        tensordict.set(self.action_key, action)
        return tensordict


class CategoricalExploration(AnnealedEpsilon):
    """Samples a heading bin from COMA's ``eps``-mixed policy and writes the env action.

    Reads ``logits_key`` ``[*B, n, U]``; samples ``u ~`` :func:`epsilon_mixed_probs` under
    exploration type ``RANDOM`` (or unset), else (or with ``greedy=True``) takes the argmax.
    Writes ``action_key`` (the bin centre, so the env stays continuous), ``index_key`` (the
    bin, for the loss) and ``epsilon_key`` ``[*B, 1]`` (the ``eps`` it acted with, 0 when greedy).
    """

    def __init__(
        self,
        bins: torch.Tensor | Sequence[float],
        *,
        eps_init: float = 1.0,
        eps_end: float = 0.1,
        annealing_episodes: int = 12_000,
        logits_key: NestedKey = ("agents", "logits"),
        action_key: NestedKey = ("agents", "action"),
        index_key: NestedKey = ("agents", "action_index"),
        epsilon_key: NestedKey = "epsilon",
        greedy: bool = False,
    ):
        super().__init__(eps_init=eps_init, eps_end=eps_end, annealing_episodes=annealing_episodes)
        self.register_buffer("bins", torch.as_tensor(bins, dtype=torch.float32).clone(), persistent=False)
        self.loc_key = unravel_key(logits_key)
        self.action_key = unravel_key(action_key)
        self.index_key = unravel_key(index_key)
        self.epsilon_key = unravel_key(epsilon_key)
        self.in_keys = [self.loc_key]
        self.out_keys = [self.action_key, self.index_key, self.epsilon_key]
        self.greedy = bool(greedy)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        logits = tensordict.get(self.loc_key)
        explore = not self.greedy and _explores()
        eps = float(self.eps) if explore else 0.0
        if explore:
            probs = epsilon_mixed_probs(logits, eps)
            index = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1).reshape(probs.shape[:-1])
        else:
            index = logits.argmax(-1)
        bins = self.bins.to(device=logits.device, dtype=logits.dtype)
        tensordict.set(self.action_key, bins[index].unsqueeze(-1))
        tensordict.set(self.index_key, index.unsqueeze(-1))
        tensordict.set(self.epsilon_key, logits.new_full((*logits.shape[:-2], 1), eps))
        return tensordict


class GaussianSampler(TensorDictModuleBase):
    """The Gaussian policy ``a ~ N(loc, exp(log_std)^2)`` around the actor's deterministic action (PPO).

    ``log_std`` ``[action_dim]`` is a learned parameter, the same for every state and UAV, so
    the actor itself stays the deterministic one every tool flies (``loc`` is the mean and the
    action evaluations take). Writes ``action_key`` unclamped: the environment clamps to
    [-1, 1], and the loss scores the sample the policy drew. Samples only under exploration
    type ``RANDOM`` (or unset), else writes ``loc``. Nothing anneals: :meth:`step` is there for
    the training loop, which steps every exploration module once per episode.

    A Normal clamped by the environment rather than a ``TanhNormal``: the actor's ``loc`` is
    already tanh-squashed, and a ``TanhNormal`` would need an unsquashed head (another actor and
    checkpoint layout) whose deterministic action is not the distribution's mean.
    """

    def __init__(
        self,
        *,
        init_std: float = 0.5,
        action_dim: int = 1,
        loc_key: NestedKey = ("agents", "loc"),
        action_key: NestedKey = ("agents", "action"),
    ):
        super().__init__()
        if not init_std > 0:
            raise ValueError(f"init_std={init_std!r} is invalid; allowed: a float > 0")
        self.log_std = nn.Parameter(torch.full((int(action_dim),), math.log(init_std)))
        self.loc_key = unravel_key(loc_key)
        self.action_key = unravel_key(action_key)
        self.in_keys = [self.loc_key]
        self.out_keys = [self.action_key]

    @property
    def std(self) -> torch.Tensor:
        return self.log_std.exp()

    def step(self, episodes: int = 1) -> None:
        """Nothing to anneal: the policy learns its own spread."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc = tensordict.get(self.loc_key)
        if _explores():
            with torch.no_grad():
                action = loc + torch.randn_like(loc) * self.std
        else:
            action = loc
        tensordict.set(self.action_key, action)
        return tensordict


class _CopyAction(TensorDictModuleBase):
    def __init__(self, loc_key: NestedKey, action_key: NestedKey):
        super().__init__()
        self.in_keys = [unravel_key(loc_key)]
        self.out_keys = [unravel_key(action_key)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.out_keys[0], tensordict.get(self.in_keys[0]))


def make_policy(actor: GRUActor, exploration: TensorDictModuleBase | None = None) -> TensorDictSequential:
    """The actor followed by the module that writes ``("agents", "action")``.

    ``exploration=None`` gives the deterministic policy: ``loc`` copied to the action (for
    a :class:`CategoricalGRUActor`, the centre of the most likely bin).
    """
    if exploration is None:
        if isinstance(actor, CategoricalGRUActor):
            exploration = CategoricalExploration(actor.bins, logits_key=actor.out_key, greedy=True)
        else:
            exploration = _CopyAction(actor.out_key, ("agents", "action"))
    return TensorDictSequential(actor, exploration)
