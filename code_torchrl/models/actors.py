"""The shared recurrent actor of every UAV (continuous and categorical) and its saved spec.

Paper, "Network Design": ``Linear(obs_dim, 32) + ReLU -> GRU(32) -> Linear(32, 32) + ReLU
-> Linear(32, 1) -> tanh``, one set of parameters for all UAVs. Key layout in
``docs/architecture.md``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules.tensordict_module.rnn import recurrent_mode

from .features import FEATURES, make_features
from .set_encoder import SetEncoder

__all__ = ["ACTOR_ENCODERS", "GRUActorNet", "GRUActor", "CategoricalGRUActor", "heading_bins", "ActorSpec",
           "build_actor"]

#: ``algo.actor_encoder``: "flat" reads the flattened observation (its weights fix n and m), "set"
#: reads the sensed objects as a set (:class:`~code_torchrl.models.set_encoder.SetEncoder`)
ACTOR_ENCODERS = ("flat", "set")


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return key if isinstance(key, tuple) else (key,)


class GRUActorNet(nn.Module):
    """The per-agent actor network on plain tensors.

    ``forward(x [N, T, obs_dim], h0 [N, H] | None, is_init [N, T] | None)`` returns
    ``(loc [N, T, out_dim], hidden [N, T, H])``, ``hidden[:, t]`` being the GRU state after
    step ``t``; the state is zeroed before every step whose ``is_init`` is true. When
    ``is_init`` is true at most at ``t = 0`` (whole-episode rows) the GRU runs in one fused
    call, else in an exact time loop. ``squash=False`` drops the final tanh (logits).
    """

    def __init__(self, obs_dim: int, hidden_size: int = 32, gru_size: int = 32, out_dim: int = 1, squash: bool = True):
        super().__init__()
        self.obs_dim = int(obs_dim)
        self.hidden_size = int(hidden_size)
        self.gru_size = int(gru_size)
        self.encoder = nn.Sequential(nn.Linear(self.obs_dim, hidden_size), nn.ReLU())
        self.gru = nn.GRU(hidden_size, gru_size, batch_first=True)
        layers = [nn.Linear(gru_size, hidden_size), nn.ReLU(), nn.Linear(hidden_size, int(out_dim))]
        if squash:
            layers.append(nn.Tanh())
        self.head = nn.Sequential(*layers)

    def forward(
        self,
        x: torch.Tensor,
        h0: torch.Tensor | None = None,
        is_init: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        N, T, _ = x.shape
        z = self.encoder(x)
        if h0 is None:
            h0 = z.new_zeros(N, self.gru_size)
        if is_init is not None:
            h0 = torch.where(is_init[:, :1], torch.zeros_like(h0), h0)
        if is_init is None or T == 1 or not bool(is_init[:, 1:].any()):
            hidden, _ = self.gru(z, h0.unsqueeze(0).contiguous())
        else:
            h = h0
            outs = []
            for t in range(T):
                if t > 0:
                    h = torch.where(is_init[:, t : t + 1], torch.zeros_like(h), h)
                y, _ = self.gru(z[:, t : t + 1], h.unsqueeze(0).contiguous())
                h = y[:, 0]
                outs.append(y)
            hidden = torch.cat(outs, 1)
        return self.head(hidden), hidden

    def step(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step on plain tensors, ``(x [N, obs_dim], h [N, H]) -> (out [N, out_dim], h' [N, H])``
        (what the onboard export traces)."""
        out, h = self.gru(self.encoder(x).unsqueeze(1), h.unsqueeze(0))
        return self.head(out[:, 0]), h[0]


class GRUActor(TensorDictModuleBase):
    """Shared-parameter recurrent actor for ``n`` agents, usable as a TorchRL policy.

    Reads ``observation_key`` ``[*B, n, *obs_shape]``, ``hidden_key`` ``[*B, n, H]``
    (zeros if absent) and ``is_init_key`` (root ``[*B, 1]`` or per agent ``[*B, n, 1]``);
    writes ``out_key`` ``[*B, n, action_dim]`` (the deterministic action in [-1, 1]) and
    ``("next", *hidden_key)``. The agent axis is folded into the batch.

    Like :class:`torchrl.modules.GRUModule` it has a step mode (one step per call, the
    hidden state carried by the env through :meth:`make_primer`) and a recurrent mode
    (``set_recurrent_mode(True)``, which TorchRL losses enable, or
    ``default_recurrent_mode=True``) where the last batch dimension is time and the state
    is reset wherever ``is_init`` is true. :meth:`forward_sequence` is the recurrent mode
    on plain tensors.

    Args:
        obs_shape: per-agent observation shape, e.g. ``(V, 4, 2)``, or an int feature size.
        n_agents: number of agents (for :meth:`make_primer`).
        hidden_size, gru_size: widths of the dense layers and of the GRU (paper: 32).
        action_dim: components of each agent's action, each squashed by the tanh.
        features: optional module applied to each agent's observation first (it must
            expose ``out_dim``), e.g. :class:`~code_torchrl.models.EgoFrameFeatures`. One
            with ``any_rows = True`` (:class:`~code_torchrl.models.SetEncoder`) takes any number
            of rows ``V``; :meth:`for_swarm` then gives the actor for another swarm.
    """

    def __init__(
        self,
        obs_shape: Sequence[int] | int,
        n_agents: int,
        *,
        hidden_size: int = 32,
        gru_size: int = 32,
        action_dim: int = 1,
        observation_key: NestedKey = ("agents", "observation"),
        hidden_key: NestedKey = ("agents", "rnn_hidden"),
        is_init_key: NestedKey = "is_init",
        out_key: NestedKey = ("agents", "loc"),
        default_recurrent_mode: bool = False,
        features: nn.Module | None = None,
    ):
        super().__init__()
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim={action_dim!r} is invalid; expected an int >= 1")
        self.action_dim = action_dim
        if isinstance(obs_shape, int):
            obs_shape = (obs_shape,)
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.features = features
        if not self.obs_shape or any(s <= 0 for s in self.obs_shape):
            raise ValueError(f"obs_shape={obs_shape!r} is invalid; expected positive sizes, e.g. (V, 4, 2)")
        if int(n_agents) < 1:
            raise ValueError(f"n_agents={n_agents!r} is invalid; expected an int >= 1")
        self.n_agents = int(n_agents)
        self.obs_dim = features.out_dim if features is not None else math.prod(self.obs_shape)
        self.net = GRUActorNet(self.obs_dim, hidden_size, gru_size, out_dim=action_dim)
        self.observation_key = unravel_key(observation_key)
        self.hidden_key = unravel_key(hidden_key)
        self.is_init_key = unravel_key(is_init_key)
        self.out_key = unravel_key(out_key)
        self.in_keys = [self.observation_key, self.hidden_key, self.is_init_key]
        self.out_keys = [self.out_key, ("next", *_as_tuple(self.hidden_key))]
        self._default_recurrent_mode = bool(default_recurrent_mode)

    @property
    def hidden_size(self) -> int:
        return self.net.gru_size

    @property
    def recurrent_mode(self) -> bool:
        mode = recurrent_mode()
        return self._default_recurrent_mode if mode is None else bool(mode)

    # ------------------------------------------------------------------ tensors
    @property
    def any_rows(self) -> bool:
        """Whether the observation may have any number of rows (a set encoder's actor)."""
        return bool(getattr(self.features, "any_rows", False))

    def for_swarm(self, n_agents: int, n_obstacles: int) -> GRUActor:
        """This actor, with the same parameter objects, for a swarm of ``n_agents`` UAVs and
        ``n_obstacles`` obstacles: its primer, its declared observation shape and the type bit
        of its set encoder follow the new swarm. Only a set encoder's actor flies another size."""
        n_agents, rows = int(n_agents), int(n_agents) + int(n_obstacles)
        if n_agents < 1 or int(n_obstacles) < 0:
            raise ValueError(f"n_agents={n_agents!r}, n_obstacles={n_obstacles!r} are invalid; "
                             "expected ints >= 1 and >= 0")
        if (n_agents, rows) == (self.n_agents, self.obs_shape[0]):
            return self
        if not self.any_rows:
            raise ValueError(
                f"this actor reads the flattened observation of {self.n_agents} UAVs and {self.obs_shape[0]} rows: "
                f"its weights fix the swarm size, so it cannot fly {n_agents} UAVs and {rows} rows; "
                "train it with algo.actor_encoder=set for other sizes")
        other = copy.copy(self)
        # its own tables of submodules, parameters and buffers, holding the same objects
        other._modules, other._parameters, other._buffers = (dict(self._modules), dict(self._parameters),
                                                             dict(self._buffers))
        other.features = self.features.for_uavs(n_agents)
        other.n_agents, other.obs_shape = n_agents, (rows, *self.obs_shape[1:])
        return other

    def _agent_inputs(self, obs: torch.Tensor) -> tuple[torch.Size, int, torch.Tensor]:
        k = len(self.obs_shape)
        tail = self.obs_shape[1:] if self.any_rows else self.obs_shape
        if tuple(obs.shape[obs.ndim - len(tail) :]) != tail or obs.ndim < k + 1:
            wanted = f"[n, V, *{tail}]" if self.any_rows else f"[n, *{self.obs_shape}]"
            raise ValueError(f"observation of shape {tuple(obs.shape)} does not end with {wanted}")
        lead = obs.shape[: obs.ndim - k - 1]
        n = obs.shape[obs.ndim - k - 1]
        if self.features is not None:
            return lead, n, self.features(obs)
        return lead, n, obs.reshape(*lead, n, self.obs_dim)

    @staticmethod
    def _agent_is_init(is_init: torch.Tensor | None, lead: torch.Size, n: int, device) -> torch.Tensor:
        if is_init is None:
            return torch.zeros(*lead, n, dtype=torch.bool, device=device)
        is_init = is_init.to(torch.bool)
        if is_init.shape == (*lead, 1) or is_init.shape == (*lead, n, 1):
            is_init = is_init.squeeze(-1)
        if is_init.shape == tuple(lead):
            is_init = is_init.unsqueeze(-1)
        return is_init.expand(*lead, n)

    def _run(self, obs, is_init, hidden, recurrent: bool):
        lead, n, x = self._agent_inputs(obs)
        init = self._agent_is_init(is_init, lead, n, x.device)  # [*lead, n]
        D, H = self.obs_dim, self.hidden_size
        if recurrent:
            if len(lead) < 1:
                raise ValueError("recurrent mode needs a time dimension: observation [*B, T, n, ...]")
            B, T = lead[:-1], lead[-1]
            xs = x.movedim(-3, -2).reshape(-1, T, D)  # [(*B, n), T, D]
            inits = init.movedim(-2, -1).reshape(-1, T)
            h0 = None if hidden is None else hidden[..., 0, :, :].reshape(-1, H)
            loc, hs = self.net(xs, h0, inits)
            loc = loc.reshape(*B, n, T, -1).movedim(-2, -3)
            hs = hs.reshape(*B, n, T, H).movedim(-2, -3)
        else:
            h0 = None if hidden is None else hidden.reshape(-1, H)
            loc, hs = self.net(x.reshape(-1, 1, D), h0, init.reshape(-1, 1))
            loc = loc.reshape(*lead, n, -1)
            hs = hs.reshape(*lead, n, H)
        return loc, hs

    def forward_sequence(
        self,
        observation: torch.Tensor,
        is_init: torch.Tensor | None = None,
        hidden: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Whole sequences: ``observation [*B, T, n, *obs_shape]`` -> ``loc [*B, T, n, action_dim]``.

        ``is_init`` is ``[*B, T, 1]`` or ``[*B, T, n, 1]`` (default: a reset at ``t = 0``
        only); ``hidden`` optionally gives the state before ``t = 0`` as ``[*B, n, H]``.
        """
        if is_init is None:
            lead = observation.shape[: observation.ndim - len(self.obs_shape) - 1]
            is_init = torch.zeros(*lead, 1, dtype=torch.bool, device=observation.device)
            is_init[..., 0, :] = True
        if hidden is not None:
            hidden = hidden.unsqueeze(-3)
        return self._run(observation, is_init, hidden, recurrent=True)[0]

    # -------------------------------------------------------------- tensordict
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        is_init = tensordict.get(self.is_init_key, None)
        hidden = tensordict.get(self.hidden_key, None)
        loc, hs = self._run(obs, is_init, hidden, recurrent=self.recurrent_mode)
        tensordict.set(self.out_keys[0], loc)
        tensordict.set(self.out_keys[1], hs)
        return tensordict

    def make_primer(self) -> TensorDictPrimer:
        """A primer that adds ``hidden_key`` ``[*B, n, H]`` to the env, zeroed at (partial) resets,
        so ``step_mdp`` carries the GRU state; append it to the env beside an ``InitTracker``."""
        key = _as_tuple(self.hidden_key)
        spec = Composite({key[-1]: Unbounded(shape=(self.n_agents, self.hidden_size))})
        if len(key) > 1:
            spec = Composite({key[-1]: spec[key[-1]]}, shape=(self.n_agents,))
            for name in reversed(key[1:-1]):
                spec = Composite({name: spec}, shape=(self.n_agents,))
            spec = Composite({key[0]: spec})
        return TensorDictPrimer(spec, expand_specs=True)

    # name used by torchrl.modules.utils.get_primers_from_module
    make_tensordict_primer = make_primer


def heading_bins(n_bins: int, low: float = -1.0, high: float = 1.0) -> torch.Tensor:
    """Bin centres ``linspace(low, high, n_bins)`` of the discretised heading change.

    An odd count has exactly 0 (straight ahead) in the middle; the paper's ten bins read
    literally would not, hence COMA's 11 by default.
    """
    if int(n_bins) < 2:
        raise ValueError(f"n_bins={n_bins!r} is invalid; expected an int >= 2")
    n = int(n_bins)
    steps = torch.arange(n, dtype=torch.float64)
    # symmetric construction so that the middle bin of an odd count is exactly 0
    return (float(low) * (n - 1 - steps) + float(high) * steps).div(n - 1).float()


class CategoricalGRUActor(GRUActor):
    """The shared recurrent actor with logits over ``n_bins`` heading bins (COMA).

    The last layer is ``Linear(32, n_bins)`` without tanh; writes ``out_key`` (default
    ``("agents", "logits")``) ``[*B, n, n_bins]``. ``bins`` holds the bin centres.
    """

    def __init__(
        self,
        obs_shape: Sequence[int] | int,
        n_agents: int,
        n_bins: int = 11,
        *,
        hidden_size: int = 32,
        gru_size: int = 32,
        observation_key: NestedKey = ("agents", "observation"),
        hidden_key: NestedKey = ("agents", "rnn_hidden"),
        is_init_key: NestedKey = "is_init",
        out_key: NestedKey = ("agents", "logits"),
        default_recurrent_mode: bool = False,
        features: nn.Module | None = None,
    ):
        super().__init__(
            obs_shape, n_agents, hidden_size=hidden_size, gru_size=gru_size, observation_key=observation_key,
            hidden_key=hidden_key, is_init_key=is_init_key, out_key=out_key,
            default_recurrent_mode=default_recurrent_mode, features=features,
        )
        self.bins = heading_bins(n_bins)  # plain tensor: not a parameter, not in the state dict
        self.n_bins = int(n_bins)
        # replaces the base's continuous net; both draw from the RNG, which seeded runs rely on
        self.net = GRUActorNet(self.obs_dim, hidden_size, gru_size, out_dim=self.n_bins, squash=False)


@dataclass(frozen=True)
class ActorSpec:
    """Everything that rebuilds a trained actor without its learner (saved in checkpoints).

    ``features``: a name of :data:`~code_torchrl.models.FEATURES`; ``n_bins > 0`` gives the
    categorical actor; ``encoder``: one of :data:`ACTOR_ENCODERS` (checkpoints saved before it
    existed hold flat actors, the default). The set encoder puts each row in the heading frame
    itself, so it goes with ``features="ego"`` only.
    """

    obs_shape: tuple[int, ...]
    n_agents: int
    hidden: int = 32
    features: str = "ego"
    n_bins: int = 0
    encoder: str = "flat"

    def __post_init__(self) -> None:
        if self.features not in FEATURES:
            raise ValueError(f"features={self.features!r} is invalid; allowed: {' | '.join(FEATURES)}")
        if self.encoder not in ACTOR_ENCODERS:
            raise ValueError(f"encoder={self.encoder!r} is invalid; allowed: {' | '.join(ACTOR_ENCODERS)}")
        if self.encoder == "set" and self.features != "ego":
            raise ValueError(f"features={self.features!r} is invalid with encoder='set'; allowed: ego")
        object.__setattr__(self, "obs_shape", tuple(int(s) for s in self.obs_shape))


def build_actor(spec: ActorSpec) -> GRUActor:
    """The (untrained) actor ``spec`` describes."""
    if spec.encoder == "set":
        if len(spec.obs_shape) != 3 or spec.obs_shape[1:] != (4, 2):
            raise ValueError(f"obs_shape={spec.obs_shape!r} is invalid for the set encoder; expected (V, 4, 2)")
        features: nn.Module | None = SetEncoder(spec.n_agents, spec.hidden)
    else:
        features = make_features(spec.features, spec.obs_shape)
    if spec.n_bins:
        return CategoricalGRUActor(spec.obs_shape, spec.n_agents, spec.n_bins, hidden_size=spec.hidden,
                                   gru_size=spec.hidden, features=features)
    return GRUActor(spec.obs_shape, spec.n_agents, hidden_size=spec.hidden, gru_size=spec.hidden, features=features)
