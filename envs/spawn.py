"""Starting episodes: scenarios drawn from the environment's generator, written into the workspace.

A full reset draws one scenario per environment; partial resets (a few environments at a
time, as collectors do) take theirs from a pool drawn in bulk, since one vectorised draw
costs about as much as a single one. Same seed → same sequence of episodes.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch

from .native import fill_columns, put_columns
from .rules import TaskRules
from .scenario import ScenarioTensors, sample_scenarios
from .workspace import Workspace

if TYPE_CHECKING:
    from .native import NativeKernel

_TWO_PI = 2 * math.pi


class Spawner:
    """Draws scenarios for ``ws``'s environments and writes them in as new episodes."""

    def __init__(self, rules: TaskRules, ws: Workspace, rng: torch.Generator, device: torch.device,
                 scenario_kwargs: dict[str, Any]) -> None:
        self.rules, self.ws, self.rng, self.device = rules, ws, rng, device
        self.scenario_kwargs = scenario_kwargs
        self.pool: dict[str, torch.Tensor] | None = None
        self.pool_next = 0
        # the compiled backend's kernel, whose put_columns / fill_columns write a new episode's columns
        # in one call (the same values as index_copy_ / index_fill_)
        self.native: NativeKernel | None = None

    def discard_pool(self) -> None:
        """Forget the scenarios drawn ahead, so that what follows depends only on the generator's state."""
        self.pool, self.pool_next = None, 0

    def tables(self, sc: ScenarioTensors) -> dict[str, torch.Tensor]:
        """Batch-last tables ``[..., k]`` of ``k`` sampled scenarios, with what the state derives from them."""
        pos = sc.uav_pos.permute(1, 2, 0)  # [n, 2, k]
        wp = sc.waypoints.permute(1, 2, 3, 0)  # [n, W, 2, k]
        seg = wp - torch.cat([pos.unsqueeze(1), wp[:, :-1]], dim=1)
        sq = seg * seg
        dirs = seg / (sq[:, :, :1] + sq[:, :, 1:]).sqrt().clamp_min(1e-6)
        d_uu, d_uo = self.rules.spawn_distances(sc.uav_pos, sc.obstacle_pos)  # B-first [k]
        wp = torch.cat([wp, dirs], dim=2)
        ovel = sc.obstacle_vel.permute(1, 2, 0)
        return {  # what the workspace derives from them too: computed here once for the whole pool
            "uav_pos": pos, "heading_plus_pi": torch.remainder(sc.uav_heading.t() + math.pi, _TWO_PI),
            "wp": wp, "obs_pos": sc.obstacle_pos.permute(1, 2, 0), "ovel": ovel,
            "obstacle_disp": ovel * self.rules.dt, "state_obstacle_vel": ovel / self.rules.uav_speed,
            "current_wp": wp[:, :1], "target_xy": wp[:, 0, :2], "min_dist_u2u": d_uu, "min_dist_u2o": d_uo,
        }

    def draw_all(self, k: int) -> dict[str, torch.Tensor]:
        """``k`` scenarios drawn now (a full reset)."""
        return self.tables(sample_scenarios(k, rng=self.rng, device=self.device, **self.scenario_kwargs))

    def draw_some(self, k: int) -> dict[str, torch.Tensor]:
        """``k`` scenarios for a partial reset, from the pool (drawn again in bulk when it runs out).

        The pool holds 256 scenarios, or two batches' worth from B = 128 on: a draw costs some sixty
        tensor operations whatever its size, and at B = 1024 a hundred environments finish per step."""
        pool = self.pool
        if pool is None or self.pool_next + k > pool["heading_plus_pi"].shape[-1]:
            pool = self.pool = self.draw_all(max(k, 256, 2 * self.ws.batch))
            self.pool_next = 0
        a, b = self.pool_next, self.pool_next + k
        self.pool_next = b
        return {key: val[..., a:b] for key, val in pool.items()}

    def write(self, t: dict[str, torch.Tensor], idx) -> None:
        """Start new episodes in the environments ``idx`` (a slice or an index tensor) from tables ``t``.

        An index tensor writes with ``index_copy_`` / ``index_fill_`` along the batch dimension
        (the same values as indexed assignment, several times faster on small tables), or with the
        compiled backend all tables in one call."""
        if isinstance(idx, slice):
            for buf, val in self._tables(t):
                buf[..., idx] = val
            for buf, val in self._fills():
                buf[..., idx] = val
            return
        tables, fills = self._tables(t), self._fills()
        put_columns(self.native, [buf for buf, _ in tables], [val for _, val in tables], idx, -1)
        fill_columns(self.native, [buf for buf, _ in fills], [val for _, val in fills], idx, -1)

    def _tables(self, t: dict[str, torch.Tensor]) -> tuple[tuple[torch.Tensor, torch.Tensor], ...]:
        """The batch-last tables a new episode takes from the drawn scenarios ``t``: (buffer, columns)."""
        ws, pos = self.ws, t["uav_pos"]
        return ((ws.uav_xy, pos), (ws.start, pos), (ws.heading_plus_pi_nb, t["heading_plus_pi"]),
                (ws.waypoints, t["wp"]), (ws.obstacle_xy, t["obs_pos"]), (ws.obstacle_vel, t["ovel"]),
                (ws.obstacle_disp, t["obstacle_disp"]), (ws.state_obstacle_vel, t["state_obstacle_vel"]),
                (ws.current_wp, t["current_wp"]), (ws.target_xy, t["target_xy"]))

    def _fills(self) -> tuple[tuple[torch.Tensor, float], ...]:
        """The per-UAV tables a new episode sets to one value: (buffer, value)."""
        ws, rules = self.ws, self.rules
        return ((ws.wp_index, 0), (ws.arrived, 0.0), (ws.active, 1.0), (ws.turn_scale, rules.max_turn),
                (ws.step_length, rules.uav_speed * rules.dt), (ws.present_uav, 1.0),
                (ws.pair_penalty_uav, 0.0), (ws.wp_not_last, float(ws.n_waypoints > 1)),
                (ws.speed_scale, 1.0))  # a new episode flies the env's speed
