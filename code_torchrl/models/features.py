"""Per-agent input features shared by the actors and the centralised critic (``algo.*_features``)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["EgoFrameFeatures", "ClosestApproachFeatures", "FEATURES", "StepMarginFeatures", "ego_frame",
           "make_features", "way_to_target"]


class EgoFrameFeatures(nn.Module):
    """Observation ``[*, V, 4, 2]`` in the UAV's own heading frame, plus the way to its target.

    Turning toward a target from world-frame vectors is an ``atan2`` that a small ReLU
    network fits poorly (docs/results/ablations.md). Every vector except the ego's absolute position
    is rotated by minus the ego heading (read from the ego velocity row); the unit
    direction to the target and its distance are appended. An arrived UAV (zero velocity)
    keeps the world frame. Output: ``[*, V * 8 + 3]``.
    """

    def __init__(self, obs_shape: Sequence[int]):
        super().__init__()
        obs_shape = tuple(int(s) for s in obs_shape)
        if len(obs_shape) != 3 or obs_shape[1:] != (4, 2):
            raise ValueError(f"obs_shape={obs_shape!r} is invalid for ego-frame features; expected (V, 4, 2)")
        self.obs_shape = obs_shape
        self.out_dim = math.prod(obs_shape) + 3

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        rotated = ego_frame(obs)
        return torch.cat([rotated.flatten(-3), way_to_target(rotated)], -1)


def ego_frame(obs: torch.Tensor) -> torch.Tensor:
    """``obs [*, V, 4, 2]`` with every vector but the ego's absolute position rotated by minus the
    ego heading (:class:`EgoFrameFeatures`; any ``V``). An arrived UAV keeps the world frame."""
    heading = obs[..., 0, 1, :]  # ego velocity / speed = (cos, sin) while flying
    moving = heading.norm(dim=-1, keepdim=True) > 0.5
    c = torch.where(moving, heading[..., :1], 1.0)[..., None, None, :]  # [*, 1, 1, 1]
    s = torch.where(moving, heading[..., 1:], 0.0)[..., None, None, :]
    x, y = obs[..., :1], obs[..., 1:]
    rotated = torch.cat([c * x + s * y, c * y - s * x], -1)
    keep_world = torch.zeros(obs.shape[-3:-1] + (1,), dtype=torch.bool, device=obs.device)
    keep_world[0, 0] = True  # the ego's absolute position (arena edges are world-fixed)
    return torch.where(keep_world, obs, rotated)


def way_to_target(rotated: torch.Tensor) -> torch.Tensor:
    """The unit direction to the ego's target and its distance, ``[*, 3]``, from :func:`ego_frame`'s output."""
    to_target = rotated[..., 0, 2, :]
    dist = to_target.norm(dim=-1, keepdim=True)
    return torch.cat([to_target / dist.clamp_min(1e-6), dist], -1)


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


class StepMarginFeatures(nn.Module):
    """What a joint action does to the safety distances this step, for a centralised critic.

    ``forward(state [*, S], action [*, n]) -> [*, 4 n]``: per UAV, the margins of
    ``TaskRules.step_margins`` (nearest UAV − ``d_v2v``, nearest obstacle − ``d_obs``, metres,
    negative = collision) as ``clamp(margin / scale, -1, 1)`` and ``sigmoid(margin / width)``.
    A collision is a cliff in ``(s, a)``: the team reward falls by ``r_collide`` when a swept
    distance crosses the safety distance, which a ReLU critic on raw positions smooths over
    (docs/results/mission-objective.md, the critic's Q on colliding steps). Here the cliff is a threshold on one
    input; the sigmoid makes it sharp, the clamped margin keeps a slope beyond it. A masked
    action (the counterfactual baselines') counts as flying straight.
    """

    def __init__(self, rules, n_agents: int, n_obstacles: int, *, scale: float = 10.0, width: float = 1.0):
        super().__init__()
        if not hasattr(rules, "step_margins"):
            raise ValueError(f"rules={rules!r} is invalid; expected the env's TaskRules")
        if scale <= 0 or width <= 0:
            raise ValueError(f"scale={scale!r}, width={width!r} are invalid; both must be > 0 (metres)")
        self.rules, self.n_agents, self.n_obstacles = rules, int(n_agents), int(n_obstacles)
        self.scale, self.width = float(scale), float(width)
        self.out_dim = 4 * self.n_agents

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        margin = self.rules.step_margins(state, action, self.n_obstacles)  # [*, n, 2]
        features = torch.cat([(margin / self.scale).clamp(-1.0, 1.0), torch.sigmoid(margin / self.width)], -1)
        return features.flatten(-2)
