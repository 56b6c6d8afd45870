"""Geometry shared by the environment, the planners and the tests.

Written by hand because it is four lines of vector algebra that must stay broadcastable
over any leading dimensions; no library offers a swept point-to-point distance on
batched torch tensors.
"""
from __future__ import annotations

import torch


def swept_distance(p_a: torch.Tensor, v_a: torch.Tensor, p_b: torch.Tensor, v_b: torch.Tensor,
                   dt: float) -> torch.Tensor:
    """Minimum distance between two points moving linearly over one step.

    ``p_*`` are positions at the start of the step and ``v_*`` constant velocities, all
    ``[..., 2]`` and broadcastable. Returns ``min_{τ∈[0, dt]} |p_a + v_a τ − p_b − v_b τ|``
    with shape ``[...]``. Checking only the step ends would miss two UAVs that pass
    through each other between two steps; this cannot.
    """
    rel = p_a - p_b
    rel_motion = (v_a - v_b) * dt
    denom = (rel_motion * rel_motion).sum(-1)
    tau = (-(rel * rel_motion).sum(-1) / denom.clamp_min(1e-12)).clamp(0.0, 1.0)
    closest = rel + rel_motion * tau.unsqueeze(-1)
    return closest.norm(dim=-1)


def unit(angle: torch.Tensor) -> torch.Tensor:
    """Unit vectors ``[..., 2]`` for headings in radians ``[...]``."""
    return torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1)


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap radians into (-π, π]."""
    return torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi
