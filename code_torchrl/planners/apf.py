"""Artificial potential fields (Khatib 1986), vectorised over environments and UAVs.

``U(p) = ½ k_att ‖p − g‖² + Σ_s ½ k_rep (1/ρ_s − 1/ρ0_s)²`` for every source ``s``
(obstacles and the other active UAVs) with ``ρ_s < ρ0_s``, where ``g`` is the UAV's
current waypoint. The UAV turns toward ``−∇U`` (clamped to ``max_turn`` per step); it
keeps its constant speed, as the environment requires.

``lookahead`` (seconds, default 0 = classic APF) places moving sources where they will
be after that time, a common variant for dynamic obstacles.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from code_torchrl.envs.physics import unit, wrap_angle

from .base import Policy


class APFPolicy(Policy):
    """Khatib potential-field planner.

    Args:
        k_att: attractive gain (per m²).
        k_rep: repulsive gain.
        rho0_obstacle: influence radius of obstacles (m).
        rho0_uav: influence radius of other UAVs (m).
        lookahead: predict moving sources this many seconds ahead (0 = current positions).
    """

    needs_env = True
    name = "apf"

    def __init__(self, *, k_att: float = 1.0, k_rep: float = 2.0e6, rho0_obstacle: float = 50.0,
                 rho0_uav: float = 25.0, lookahead: float = 0.0) -> None:
        super().__init__()
        if k_att < 0 or k_rep < 0 or rho0_obstacle <= 0 or rho0_uav <= 0 or lookahead < 0:
            raise ValueError("APFPolicy: gains must be >= 0, influence radii > 0 and lookahead >= 0")
        self.k_att, self.k_rep = float(k_att), float(k_rep)
        self.rho0_obstacle, self.rho0_uav, self.lookahead = float(rho0_obstacle), float(rho0_uav), float(lookahead)

    def force(self) -> torch.Tensor:
        """``−∇U`` at every UAV, ``[B, n, 2]``."""
        e = self._require_env()
        pos, active = e.uav_pos, ~e.arrived
        force = -self.k_att * (pos - e.current_waypoint)
        v_uav = unit(e.uav_heading) * e.uav_speed * active.unsqueeze(-1)
        sources = [(e.obs_pos + self.lookahead * e.obs_vel, self.rho0_obstacle, None)]
        eye = torch.eye(e.n_uavs, dtype=torch.bool, device=e.device)
        sources.append((pos + self.lookahead * v_uav, self.rho0_uav, active[:, None, :] & ~eye))
        for src, rho0, mask in sources:
            if src.shape[1] == 0:
                continue
            diff = pos[:, :, None] - src[:, None]  # [B, n, S, 2]
            rho = diff.norm(dim=-1).clamp_min(1e-3)
            mag = self.k_rep * (1.0 / rho - 1.0 / rho0) / rho**2
            mag = torch.where(rho < rho0, mag, torch.zeros_like(mag))
            if mask is not None:
                mag = mag * mask
            force = force + ((mag / rho).unsqueeze(-1) * diff).sum(2)
        return force

    @torch.no_grad()
    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        e = self._require_env()
        f = self.force()
        desired = torch.atan2(f[..., 1], f[..., 0])
        turn = wrap_angle(desired - e.uav_heading)
        self.last_planned = int(e.batch_size[0] * e.n_uavs)
        return (turn / e.max_turn).clamp(-1.0, 1.0)
