"""Networks of CoDe: the shared recurrent actor, its exploration, and the centralised critic.

Architecture (paper, "Network Design"):

* actor, one per UAV with parameters shared by all UAVs:
  ``Linear(obs_dim, 32) + ReLU -> GRU(32) -> Linear(32, 32) + ReLU -> Linear(32, 1) -> tanh``;
* centralised critic ``f_w(s, o, a)``: one ``Linear(., 32)`` branch each for the global
  state, the joint observation and the joint action, concatenated, then
  ``Linear(96, 256) + ReLU -> Linear(256, 1)`` = ``Q_tot``.

Comparison algorithms add (same layer sizes where the algorithm allows):

* :class:`CategoricalGRUActor` + :class:`CategoricalExploration` - the same recurrent
  actor with a softmax over ``n_bins`` heading bins (COMA);
* :class:`BranchCritic` - the critic layout above for any list of inputs and outputs,
  specialised as :class:`AgentCritic` (per-agent ``Q_i(o_i, a_i)``, VDN and IQL),
  :class:`ShapleyCritic` (marginal contribution ``Phi_i``, Shapley Q) and
  :class:`ComaCritic` (``Q_i(s, o, u_{-i}, .)`` for every bin of agent ``i``).

Key layout (see ``docs/architecture.md``): per-agent entries live under the ``"agents"``
group with shape ``[*B, n, ...]``; ``"is_init"`` (from :class:`torchrl.envs.InitTracker`)
and ``"done"`` sit at the root with shape ``[*B, 1]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules.tensordict_module.rnn import recurrent_mode

from code_torchrl.losses.common import epsilon_mixed_probs

__all__ = [
    "GRUActorNet",
    "GRUActor",
    "EgoFrameFeatures",
    "ClosestApproachFeatures",
    "FEATURES",
    "make_features",
    "EpsilonMixExploration",
    "CentralCritic",
    "make_policy",
    "heading_bins",
    "epsilon_mixed_probs",
    "agent_one_hot",
    "CategoricalGRUActor",
    "CategoricalExploration",
    "BranchCritic",
    "AgentCritic",
    "ShapleyCritic",
    "ComaCritic",
]


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return key if isinstance(key, tuple) else (key,)


class GRUActorNet(nn.Module):
    """The per-agent actor network on plain tensors.

    ``forward(x [N, T, obs_dim], h0 [N, H] | None, is_init [N, T] | None)`` returns
    ``(loc [N, T, out_dim], hidden [N, T, H])`` where ``hidden[:, t]`` is the GRU state
    *after* step ``t`` (``out_dim = 1`` with a final tanh by default; ``squash=False``
    gives raw outputs, e.g. logits). The hidden state is reset to zero before every step
    whose ``is_init`` is true. When ``is_init`` is true at most at ``t = 0`` (whole-episode batches) the GRU
    runs in one fused call over the sequence; otherwise it falls back to a time loop
    that resets the state between steps (exact, slower).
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


class EgoFrameFeatures(nn.Module):
    """Observation ``[*, V, 4, 2]`` in the UAV's own heading frame, plus the way to its target.

    The environment reports x/y vectors in the world frame, as the paper does. Turning
    toward a target is then an ``atan2`` of world-frame vectors, which a small ReLU
    network fits poorly, worst of all near the target where the offset is tiny. This
    module rotates every vector (velocities, relative positions, target offset, original
    velocity; not the ego's absolute position) by minus the ego heading, taken from the
    ego velocity row, and appends the unit direction to the target and its distance.
    An arrived UAV (zero velocity) keeps the world frame. Output: ``[*, V * 8 + 3]``.
    """

    def __init__(self, obs_shape: Sequence[int]):
        super().__init__()
        obs_shape = tuple(int(s) for s in obs_shape)
        if len(obs_shape) != 3 or obs_shape[1:] != (4, 2):
            raise ValueError(f"obs_shape={obs_shape!r} is invalid for ego-frame features; expected (V, 4, 2)")
        self.obs_shape = obs_shape
        self.out_dim = math.prod(obs_shape) + 3

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        heading = obs[..., 0, 1, :]  # ego velocity / speed = (cos, sin) while flying
        moving = heading.norm(dim=-1, keepdim=True) > 0.5
        c = torch.where(moving, heading[..., :1], 1.0)[..., None, None, :]  # [*, 1, 1, 1]
        s = torch.where(moving, heading[..., 1:], 0.0)[..., None, None, :]
        x, y = obs[..., :1], obs[..., 1:]
        rotated = torch.cat([c * x + s * y, c * y - s * x], -1)
        keep_world = torch.zeros(obs.shape[-3:-1] + (1,), dtype=torch.bool, device=obs.device)
        keep_world[0, 0] = True  # the ego's absolute position (arena edges are world-fixed)
        rotated = torch.where(keep_world, obs, rotated)
        to_target = rotated[..., 0, 2, :]
        dist = to_target.norm(dim=-1, keepdim=True)
        return torch.cat([rotated.flatten(-3), to_target / dist.clamp_min(1e-6), dist], -1)


class ClosestApproachFeatures(EgoFrameFeatures):
    """Ego-frame features plus, for every other row, where its closest approach lies.

    Avoiding a moving object depends on the closest point of approach under the current
    velocities: the time until it, ``tau* = max(0, -p.w / |w|^2)`` (``p`` the relative
    position, ``w`` the relative velocity), and the distance then, ``|p + w tau*|``. Both
    are products and quotients of the inputs, which a 32-unit ReLU layer approximates
    coarsely exactly where it matters (a near miss against a hit). Positions are in
    sensing ranges and velocities in UAV speeds, so ``tau*`` is in units of
    ``sensing_range / uav_speed`` (clipped at ``max_tau``) and the distance in sensing
    ranges. Rows the UAV does not sense (all zero) report the safe values
    (``max_tau``, distance 1). Output: ``[*, V * 8 + 3 + 2 * (V - 1)]``.
    """

    def __init__(self, obs_shape: Sequence[int], max_tau: float = 2.0):
        super().__init__(obs_shape)
        if not max_tau > 0:
            raise ValueError(f"max_tau={max_tau!r} is invalid; expected a positive number")
        self.max_tau = float(max_tau)
        self.out_dim += 2 * (self.obs_shape[0] - 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        rel_pos = obs[..., 1:, 0, :]  # [*, V-1, 2]
        rel_vel = obs[..., 1:, 1, :] - obs[..., :1, 1, :]
        sensed = obs[..., 1:, :, :].flatten(-2).ne(0).any(-1)  # [*, V-1]
        speed2 = (rel_vel * rel_vel).sum(-1)
        closing = -(rel_pos * rel_vel).sum(-1)
        tau = torch.where(speed2 > 1e-12, closing / speed2.clamp_min(1e-12), 0.0).clamp(0.0, self.max_tau)
        miss = (rel_pos + rel_vel * tau[..., None]).norm(dim=-1)
        tau = torch.where(sensed, tau, self.max_tau)
        miss = torch.where(sensed, miss, 1.0)
        return torch.cat([super().forward(obs), tau, miss], -1)


#: ``algo.actor_features`` / ``algo.critic_features`` -> the per-agent input transform (``None``: the raw array)
FEATURES = {"raw": None, "ego": EgoFrameFeatures, "ego_approach": ClosestApproachFeatures}


def make_features(name: str, obs_shape: Sequence[int]) -> nn.Module | None:
    """The per-agent observation transform called ``name`` (a key of :data:`FEATURES`)."""
    try:
        builder = FEATURES[name]
    except KeyError:
        raise ValueError(f"features {name!r} are not available; allowed: {' | '.join(FEATURES)}") from None
    return None if builder is None else builder(obs_shape)


class GRUActor(TensorDictModuleBase):
    """Shared-parameter recurrent actor for ``n`` agents, usable as a TorchRL policy.

    Reads ``observation_key`` ``[*B, n, *obs_shape]``, ``hidden_key`` ``[*B, n, H]``
    (optional, zeros if absent) and ``is_init_key`` (optional; root ``[*B, 1]`` broadcast
    over agents, or per-agent ``[*B, n, 1]``). Writes ``out_key`` ``[*B, n, action_dim]``
    (the deterministic action in [-1, 1]; default ``("agents", "loc")``) and
    ``("next", *hidden_key)`` ``[*B, n, H]``. The agent axis is folded into the batch, so
    every agent runs the same parameters on its own observation history.

    Two modes, following :class:`torchrl.modules.GRUModule`:

    * step mode (default, e.g. inside a collector): one step per call; the hidden state
      is read from ``hidden_key``, zeroed where ``is_init`` is true, and the new one is
      written to ``("next", *hidden_key)``, which the environment's ``step_mdp`` carries
      to the root for the next call as long as the key is in the env specs - append
      :meth:`make_primer` to the environment (with an ``InitTracker``);
    * recurrent mode (inside ``torchrl.modules.set_recurrent_mode(True)``, which TorchRL
      losses enable in ``forward``, or ``default_recurrent_mode=True``): the last batch
      dimension is time; the initial hidden state is ``hidden_key`` at ``t = 0`` (zeros if
      absent) and the state is reset wherever ``is_init`` is true.
      ``("next", *hidden_key)[..., t, :, :]`` is the hidden state after step ``t``.

    :meth:`forward_sequence` is the same recurrent computation on plain tensors.

    Args:
        obs_shape: per-agent observation shape, e.g. ``(V, 4, 2)``, or an int feature size.
        n_agents: number of agents (only needed for :meth:`make_primer`).
        hidden_size: width of the fully connected layers (paper: 32).
        gru_size: GRU width (paper: 32).
        action_dim: components of each agent's action (1: the swarm's heading change;
            2 for e.g. VMAS's 2-D forces); every component is squashed by the tanh.
        observation_key, hidden_key, is_init_key, out_key: tensordict keys.
        default_recurrent_mode: mode used when no ``set_recurrent_mode`` context is active.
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
    def _agent_inputs(self, obs: torch.Tensor) -> tuple[torch.Size, int, torch.Tensor]:
        k = len(self.obs_shape)
        if tuple(obs.shape[obs.ndim - k :]) != self.obs_shape or obs.ndim < k + 1:
            raise ValueError(
                f"observation of shape {tuple(obs.shape)} does not end with [n, *{self.obs_shape}]"
            )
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
        """Runs whole sequences: ``observation [*B, T, n, *obs_shape]`` -> ``loc [*B, T, n, action_dim]``.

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

    def make_primer(self):
        """A :class:`~torchrl.envs.TensorDictPrimer` that adds ``hidden_key`` ``[*B, n, H]`` to the env.

        It zero-initialises the hidden state at (partial) resets and registers the key in
        the env specs so ``step_mdp`` carries ``("next", *hidden_key)`` to the next step.
        Append it to the environment together with :class:`~torchrl.envs.InitTracker`.
        """
        from torchrl.data import Composite, Unbounded
        from torchrl.envs import TensorDictPrimer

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


class EpsilonMixExploration(TensorDictModuleBase):
    """The paper's exploration ``a = pi(o) * (1 - eps) + N * eps``, ``N ~ Normal(0, noise_std^2)``.

    Reads ``loc_key`` and writes ``action_key`` (clipped to ``[low, high]``). ``eps`` is
    annealed exponentially from ``eps_init`` to ``eps_end`` over ``annealing_episodes``
    calls of :meth:`step` (call it once per finished episode; ``step(k)`` for ``k``
    episodes). Noise is applied only when the exploration type is ``RANDOM`` or unset
    (TorchRL collectors); under ``set_exploration_type(DETERMINISTIC/MODE/MEAN)`` the
    action equals the deterministic actor output.
    """

    def __init__(
        self,
        *,
        eps_init: float = 1.0,
        eps_end: float = 0.1,
        annealing_episodes: int = 12_000,
        noise_std: float = 1.0,
        loc_key: NestedKey = ("agents", "loc"),
        action_key: NestedKey = ("agents", "action"),
        low: float = -1.0,
        high: float = 1.0,
    ):
        super().__init__()
        if not 0.0 < eps_end <= eps_init <= 1.0:
            raise ValueError(f"eps_init={eps_init!r}, eps_end={eps_end!r} are invalid; need 0 < eps_end <= eps_init <= 1")
        if annealing_episodes < 1:
            raise ValueError(f"annealing_episodes={annealing_episodes!r} is invalid; need an int >= 1")
        self.loc_key = unravel_key(loc_key)
        self.action_key = unravel_key(action_key)
        self.in_keys = [self.loc_key]
        self.out_keys = [self.action_key]
        self.eps_init, self.eps_end = float(eps_init), float(eps_end)
        self.annealing_episodes = int(annealing_episodes)
        self.noise_std, self.low, self.high = float(noise_std), float(low), float(high)
        self.register_buffer("eps", torch.tensor(self.eps_init))
        self.register_buffer("episodes", torch.tensor(0, dtype=torch.long))

    def step(self, episodes: int = 1) -> None:
        self.episodes += int(episodes)
        frac = min(int(self.episodes) / self.annealing_episodes, 1.0)
        self.eps.fill_(self.eps_init * (self.eps_end / self.eps_init) ** frac)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc = tensordict.get(self.loc_key)
        etype = exploration_type()
        if etype is None or etype == ExplorationType.RANDOM:
            noise = torch.randn_like(loc) * self.noise_std
            action = (loc * (1 - self.eps) + noise * self.eps).clamp(self.low, self.high)
        else:
            action = loc
        tensordict.set(self.action_key, action)
        return tensordict


def make_policy(actor: GRUActor, exploration: EpsilonMixExploration | None = None) -> TensorDictSequential:
    """Collector policy: the actor followed by the exploration (which writes the action).

    With ``exploration=None`` a noise-free module copying ``loc`` to the action is used,
    which gives the deterministic evaluation policy (for a :class:`CategoricalGRUActor`:
    the centre of the most likely bin). Alternatively build the actor with
    ``out_key=("agents", "action")`` for a policy without any second module.
    """
    if exploration is None:
        if isinstance(actor, CategoricalGRUActor):
            exploration = CategoricalExploration(actor.bins, logits_key=actor.out_key, greedy=True)
        else:
            exploration = _CopyAction(actor.out_key, ("agents", "action"))
    return TensorDictSequential(actor, exploration)


class _CopyAction(TensorDictModuleBase):
    def __init__(self, loc_key, action_key):
        super().__init__()
        self.in_keys = [unravel_key(loc_key)]
        self.out_keys = [unravel_key(action_key)]

    def forward(self, tensordict):
        return tensordict.set(self.out_keys[0], tensordict.get(self.in_keys[0]))


class CentralCritic(nn.Module):
    """Centralised critic ``Q_tot = f_w(s, o, a)``.

    ``forward(state [*, S] | None, observation [*, n * obs_dim], action [*, n],
    action_mask [*, n] | None) -> [*, 1]``; with ``action_dim = d > 1`` the joint action
    is ``[*, n, d]`` and the mask still ``[*, n]``, one bit per agent.

    * each input has its own ``Linear(., 32)`` branch followed by ReLU (the paper gives
      the branch width, not its activation; ReLU is our choice);
    * the action branch takes ``[action, action_mask]`` (``2n`` inputs, ``n d + n`` for
      ``d``-component actions): a masked action is set to 0 *and* its mask bit to 0,
      because 0 is also the real action "straight ahead"; ``action_mask=None`` means
      every action is present;
    * the branches are concatenated -> ``Linear(96, 256) + ReLU -> Linear(256, 1)``;
      ``depth = k > 1`` adds ``k - 1`` more ``Linear(256, 256) + ReLU`` layers before the
      output (the paper's critic has one: its action and observation meet in a single
      ReLU layer, which is where whether an action leads into an obstacle must be decided).
    * ``state_dim=None`` or ``0`` drops the state branch (``Linear(64, 256)``); ``state``
      is then ignored.

    Leading dimensions are arbitrary and only need to *broadcast* between the inputs:
    e.g. ``state [E, T, 1, S]``, ``observation [E, T, 1, n*D]`` and ``action [E, T, C, n]``
    evaluate ``C`` counterfactual joint actions in one call. The first dense layer is
    applied per branch (the same parameters as ``Linear`` on the concatenation), so the
    state and observation parts are computed once, not ``C`` times.
    """

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        state_dim: int | None,
        *,
        branch_size: int = 32,
        hidden_size: int = 256,
        features: nn.Module | None = None,
        action_dim: int = 1,
        depth: int = 1,
    ):
        super().__init__()
        if not isinstance(depth, int) or depth < 1:
            raise ValueError(f"depth={depth!r} is invalid; expected an int >= 1")
        if int(n_agents) < 1 or int(obs_dim) < 1:
            raise ValueError(f"n_agents={n_agents!r}, obs_dim={obs_dim!r} are invalid; need ints >= 1")
        if not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim={action_dim!r} is invalid; expected an int >= 1")
        self.n_agents, self.obs_dim, self.action_dim = int(n_agents), int(obs_dim), action_dim
        self.state_dim = int(state_dim) if state_dim else 0
        # optional per-agent feature map (e.g. EgoFrameFeatures) applied to each agent's
        # observation before the joint observation branch
        self.features = features
        branch_in = self.n_agents * (features.out_dim if features is not None else self.obs_dim)
        self.state_branch = nn.Linear(self.state_dim, branch_size) if self.state_dim else None
        self.obs_branch = nn.Linear(branch_in, branch_size)
        self.action_branch = nn.Linear((action_dim + 1) * self.n_agents, branch_size)
        n_branches = 3 if self.state_dim else 2
        self.joint = nn.Linear(n_branches * branch_size, hidden_size)
        self.deeper = nn.ModuleList(nn.Linear(hidden_size, hidden_size) for _ in range(depth - 1))
        self.out = nn.Linear(hidden_size, 1)
        self.branch_size = branch_size

    def forward(
        self,
        state: torch.Tensor | None,
        observation: torch.Tensor,
        action: torch.Tensor,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if self.action_dim > 1:
            if tuple(action.shape[-2:]) != (self.n_agents, self.action_dim):
                raise ValueError(
                    f"action of shape {tuple(action.shape)} does not end with [n={self.n_agents}, d={self.action_dim}]"
                )
            if action_mask is None:
                action_mask = action.new_ones(action.shape[:-1])
            action = action.flatten(-2)  # [*, n * d]: agent 0's components, then agent 1's, ...
        elif action_mask is None:
            action_mask = torch.ones_like(action)
        a = torch.cat([action, action_mask.to(action.dtype)], -1)
        if self.features is not None:
            per_agent = observation.unflatten(-1, (self.n_agents, *self.features.obs_shape))
            observation = self.features(per_agent).flatten(-2)
        embeddings = [F.relu(self.obs_branch(observation)), F.relu(self.action_branch(a))]
        if self.state_branch is not None:
            if state is None:
                raise ValueError("this critic was built with a state branch: pass state [*, S]")
            embeddings.insert(0, F.relu(self.state_branch(state)))
        if not self.deeper:
            return _joint_head(self.joint, self.out, embeddings, self.branch_size)
        h = F.relu(_joint_of_branches(self.joint, embeddings, self.branch_size))
        for layer in self.deeper:
            h = F.relu(layer(h))
        return self.out(h)


class CriticEnsemble(nn.Module):
    """``k`` independently initialised critics on the same inputs (TD3's twin critics for ``k = 2``).

    ``forward(*inputs, member=None) -> [*, k]``, one column per member, or ``[*, 1]`` of
    one member; losses read ``n_members`` to take the minimum in their TD targets.
    """

    def __init__(self, critics: Sequence[nn.Module]):
        super().__init__()
        if len(critics) < 1:
            raise ValueError("CriticEnsemble needs at least one critic")
        self.members = nn.ModuleList(critics)
        self.n_members = len(self.members)

    def forward(self, *inputs, member: int | None = None) -> torch.Tensor:
        if member is not None:
            return self.members[member](*inputs)
        return torch.cat([critic(*inputs) for critic in self.members], -1)


def _joint_head(joint: nn.Linear, out: nn.Linear, embeddings: Sequence[torch.Tensor], branch_size: int,
                chunk_rows: int = 4096) -> torch.Tensor:
    """``out(relu(joint(cat(embeddings))))`` with a fast path for counterfactual batches.

    Baselines evaluate C variants of the joint action per step without gradients: the
    state/observation part ``[..., 1, H]`` is shared and only the action part
    ``[..., C, H]`` differs. The generic path materialises several ``[..., C, H]``
    temporaries (H = 256), which is memory-bound; here the rows are processed in chunks
    that stay in cache, with in-place bias and ReLU, giving the same values.
    """
    *shared, last = embeddings
    if torch.is_grad_enabled() or last.ndim < 2 or not shared or out.out_features != 1:
        return out(F.relu(_joint_of_branches(joint, embeddings, branch_size)))
    weights = joint.weight.split(branch_size, dim=1)
    pre = joint.bias
    for w, e in zip(weights[:-1], shared):
        pre = pre + F.linear(e, w)
    lead = torch.broadcast_shapes(pre.shape[:-1], last.shape[:-1])
    if pre.ndim < 2 or pre.shape[-2] != 1 or tuple(lead[:-1]) != tuple(pre.shape[:-2]):
        return out(F.relu(_joint_of_branches(joint, embeddings, branch_size)))
    C = lead[-1]
    pre = pre.reshape(-1, 1, pre.shape[-1])
    act = last.expand(*lead, last.shape[-1]).reshape(pre.shape[0], C, -1)
    w_act, w_out, b_out = weights[-1].t(), out.weight[0], out.bias
    result = act.new_empty(pre.shape[0], C)
    step = max(1, chunk_rows // max(C, 1))
    for start in range(0, pre.shape[0], step):
        h = torch.matmul(act[start:start + step], w_act)
        h.add_(pre[start:start + step]).relu_()
        torch.add(torch.matmul(h, w_out), b_out, out=result[start:start + step])
    return result.reshape(*lead, 1)


def _joint_of_branches(joint: nn.Linear, embeddings: Sequence[torch.Tensor], branch_size: int) -> torch.Tensor:
    """``joint(cat(embeddings, -1))`` without materialising the broadcast concatenation.

    The first dense layer is applied per branch (the same parameters as ``Linear`` on the
    concatenation), so a branch with fewer leading dimensions is computed once and only
    broadcast in the sum.
    """
    weights = joint.weight.split(branch_size, dim=1)
    h = joint.bias
    for w, e in zip(weights, embeddings):
        h = h + F.linear(e, w)
    return h


# --------------------------------------------------------------------------- categorical actor (COMA)
def heading_bins(n_bins: int, low: float = -1.0, high: float = 1.0) -> torch.Tensor:
    """Bin centres ``linspace(low, high, n_bins)`` of the discretised heading change.

    With an odd ``n_bins`` the middle bin is exactly 0 (straight ahead), the action every
    path-following UAV needs most of the time; ``linspace(-1, 1, 10)`` (the paper's "ten
    actions from [-90, 90] degrees" read literally) has no 0 and would force a zig-zag.
    COMA therefore uses 11 bins by default (18 degree steps for ``max_turn = 90``).
    """
    if int(n_bins) < 2:
        raise ValueError(f"n_bins={n_bins!r} is invalid; expected an int >= 2")
    n = int(n_bins)
    steps = torch.arange(n, dtype=torch.float64)
    # symmetric construction so that the middle bin of an odd count is exactly 0
    return (float(low) * (n - 1 - steps) + float(high) * steps).div(n - 1).float()


class CategoricalGRUActor(GRUActor):
    """The shared recurrent actor with a softmax head over ``n_bins`` heading bins (COMA).

    Same layers (and optional ``features``) as :class:`GRUActor` except the last:
    ``Linear(32, n_bins)`` logits, no tanh. Writes ``out_key`` (default ``("agents", "logits")``) ``[*B, n, n_bins]``;
    :class:`CategoricalExploration` turns the logits into the env action. ``bins`` holds
    the bin centres in ``[-1, 1]`` (:func:`heading_bins`).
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
        self.net = GRUActorNet(self.obs_dim, hidden_size, gru_size, out_dim=self.n_bins, squash=False)


class CategoricalExploration(EpsilonMixExploration):
    """Samples a heading bin from COMA's ``eps``-mixed policy and writes the env action.

    Reads ``logits_key`` ``[*B, n, U]``. Under exploration type ``RANDOM`` (or unset, as
    in collectors) it samples ``u ~ (1 - eps) softmax(logits) + eps / U``
    (:func:`epsilon_mixed_probs`, pymarl's COMA action selection); under any other type,
    or with ``greedy=True``, it takes ``argmax(logits)``. Writes

    * ``action_key`` ``[*B, n, 1]``: the bin centre in ``[-1, 1]``, so the environment
      stays continuous;
    * ``index_key`` ``[*B, n, 1]`` (long): the chosen bin, which the COMA loss needs;
    * ``epsilon_key`` ``[*B, 1]``: the ``eps`` the action was drawn with (0 when greedy),
      so an on-policy loss evaluates the same mixed policy that acted.

    ``eps`` is annealed exactly as in :class:`EpsilonMixExploration` (``step`` once per
    finished episode).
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
        super().__init__(
            eps_init=eps_init, eps_end=eps_end, annealing_episodes=annealing_episodes, noise_std=0.0,
            loc_key=logits_key, action_key=action_key,
        )
        self.register_buffer("bins", torch.as_tensor(bins, dtype=torch.float32).clone(), persistent=False)
        self.index_key = unravel_key(index_key)
        self.epsilon_key = unravel_key(epsilon_key)
        self.out_keys = [self.action_key, self.index_key, self.epsilon_key]
        self.greedy = bool(greedy)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        logits = tensordict.get(self.loc_key)
        etype = exploration_type()
        explore = not self.greedy and (etype is None or etype == ExplorationType.RANDOM)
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


# --------------------------------------------------------------------------- critics of the comparisons
class BranchCritic(nn.Module):
    """The paper's critic layout for any inputs: one ``Linear(d_k, 32) + ReLU`` branch per
    input, concatenated, ``Linear(., 256) + ReLU -> Linear(256, out_dim)``.

    :meth:`branches_forward` takes the inputs in the order of ``in_dims``; their leading
    dimensions only need to broadcast (the first dense layer is applied per branch, see
    :class:`CentralCritic`).
    """

    def __init__(self, in_dims: Sequence[int], out_dim: int = 1, *, branch_size: int = 32, hidden_size: int = 256):
        super().__init__()
        if not in_dims or any(int(d) < 1 for d in in_dims):
            raise ValueError(f"in_dims={list(in_dims)!r} is invalid; expected positive input sizes")
        self.branch_size = int(branch_size)
        self.branches = nn.ModuleList(nn.Linear(int(d), self.branch_size) for d in in_dims)
        self.joint = nn.Linear(len(in_dims) * self.branch_size, hidden_size)
        self.out = nn.Linear(hidden_size, int(out_dim))

    def branches_forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        if len(inputs) != len(self.branches):
            raise ValueError(f"expected {len(self.branches)} inputs, got {len(inputs)}")
        embeddings = [F.relu(branch(x)) for branch, x in zip(self.branches, inputs)]
        return _joint_head(self.joint, self.out, embeddings, self.branch_size)


def agent_one_hot(n_agents: int, like: torch.Tensor) -> torch.Tensor:
    """``[n, n]`` identity: row ``i`` is agent ``i``'s one-hot id (dtype/device of ``like``)."""
    return torch.eye(n_agents, dtype=like.dtype, device=like.device)


class AgentCritic(BranchCritic):
    """Per-agent critic ``Q_i(o_i, a_i)`` with parameters shared by all agents (VDN, IQL).

    ``forward(observation [*, n, D], action [*, n]) -> [*, n]``. Branches: the agent's own
    flattened observation concatenated with its one-hot id (``agent_id=True``: agents
    share parameters, as FACMAC's critics, yet can still specialise), and its own action.
    No other agent's observation or action enters ``Q_i``.
    """

    def __init__(self, n_agents: int, obs_dim: int, *, agent_id: bool = True, branch_size: int = 32, hidden_size: int = 256):
        self.n_agents, self.obs_dim, self.agent_id = int(n_agents), int(obs_dim), bool(agent_id)
        super().__init__([self.obs_dim + (self.n_agents if agent_id else 0), 1],
                         branch_size=branch_size, hidden_size=hidden_size)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = observation
        if self.agent_id:
            ids = agent_one_hot(self.n_agents, x).expand(*x.shape[:-1], self.n_agents)
            x = torch.cat([x, ids], -1)
        return self.branches_forward(x, action.unsqueeze(-1)).squeeze(-1)


class ShapleyCritic(BranchCritic):
    """Marginal-contribution critic ``Phi_i(s, o, a_{C+i})`` of Shapley Q (SQDDPG).

    ``forward(state [*, S] | None, observation [*, n * D], action [*, n], action_mask [*, n],
    agent [*, n]) -> [*, 1]``: branches for the state, the joint observation and
    ``[action * mask, mask, agent one-hot]``. Agents outside the coalition ``C + {i}`` have
    action 0 *and* mask bit 0 (0 is also the real action "straight ahead"); ``agent``
    says whose contribution is asked for. ``state_dim=None`` drops the state branch.
    """

    def __init__(self, n_agents: int, obs_dim: int, state_dim: int | None, *, branch_size: int = 32, hidden_size: int = 256):
        self.n_agents, self.obs_dim = int(n_agents), int(obs_dim)
        self.state_dim = int(state_dim) if state_dim else 0
        dims = ([self.state_dim] if self.state_dim else []) + [self.n_agents * self.obs_dim, 3 * self.n_agents]
        super().__init__(dims, branch_size=branch_size, hidden_size=hidden_size)

    def forward(self, state, observation, action, action_mask, agent) -> torch.Tensor:
        mask = action_mask.to(action.dtype)
        a, m, ag = torch.broadcast_tensors(action * mask, mask, agent.to(action.dtype))
        inputs = [observation, torch.cat([a, m, ag], -1)]
        if self.state_dim:
            if state is None:
                raise ValueError("this critic was built with a state branch: pass state [*, S]")
            inputs.insert(0, state)
        return self.branches_forward(*inputs)


class ComaCritic(BranchCritic):
    """COMA's critic: ``Q_i(s, o, u_{-i}, .)`` for every bin of agent ``i`` in one output.

    ``forward(state [*, S] | None, observation [*, n * D], others [*, n * U], agent [*, n])
    -> [*, U]``: branches for the state, the joint observation and
    ``[one-hot actions of all agents with agent i's own row zeroed, agent one-hot]``
    (:meth:`action_inputs` builds them for all agents at once).
    """

    def __init__(self, n_agents: int, obs_dim: int, state_dim: int | None, n_bins: int, *,
                 branch_size: int = 32, hidden_size: int = 256):
        self.n_agents, self.obs_dim, self.n_bins = int(n_agents), int(obs_dim), int(n_bins)
        self.state_dim = int(state_dim) if state_dim else 0
        dims = ([self.state_dim] if self.state_dim else []) + [self.n_agents * self.obs_dim, self.n_agents * (self.n_bins + 1)]
        super().__init__(dims, out_dim=self.n_bins, branch_size=branch_size, hidden_size=hidden_size)

    def action_inputs(self, index: torch.Tensor, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """``index [*, n]`` chosen bins -> ``(others [*, n (agent i), n * U], agent [n, n])``.

        Row ``i`` of ``others`` holds the one-hot actions of every agent but ``i`` (agent
        ``i``'s own slot is zero).
        """
        n, U = self.n_agents, self.n_bins
        onehot = F.one_hot(index, U).to(dtype)  # [*, n, U]
        keep = 1 - torch.eye(n, dtype=dtype, device=index.device)  # [i, j]
        others = onehot.unsqueeze(-3) * keep.unsqueeze(-1)  # [*, i, j, U]
        return others.flatten(-2), torch.eye(n, dtype=dtype, device=index.device)

    def forward(self, state, observation, others, agent) -> torch.Tensor:
        lead = torch.broadcast_shapes(others.shape[:-1], agent.shape[:-1])
        a = torch.cat([others.expand(*lead, -1), agent.to(others.dtype).expand(*lead, -1)], -1)
        inputs = [observation, a]
        if self.state_dim:
            if state is None:
                raise ValueError("this critic was built with a state branch: pass state [*, S]")
            inputs.insert(0, state)
        return self.branches_forward(*inputs)
