"""Batch-first access to the environment's batch-last simulator state.

Each property of :class:`StateAccess` returns a view of the workspace, B first;
assigning to it (``env.uav_pos = t``) copies ``t`` in and refreshes the derived tables.
After an in-place write through a view, call ``refresh_derived``. :meth:`StateAccess.get_state`
and :meth:`StateAccess.set_state` move the whole state as a :class:`~code_torchrl.envs.rules.SwarmState`,
the form the rules are written for.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import torch

from .rules import SwarmState
from .workspace import Workspace

_TWO_PI = 2 * math.pi


def _state_view(view: Callable[[Any], torch.Tensor], doc: str) -> property:
    """A property that returns the workspace view ``view(env)`` and copies an assigned value into it."""

    def assign(self, value) -> None:
        self._assign(view(self), value)

    return property(view, assign, doc=doc)


class StateAccess:
    """The B-first state properties of :class:`~code_torchrl.envs.swarm.SwarmAvoidanceEnv` (a mixin).

    The class using it provides ``_ws`` (the :class:`Workspace`), ``_metric`` (the running
    metrics), ``_scalar`` (the B = 1 kernel), ``device``, ``batch_size``, ``n_uavs`` and ``n_waypoints``.
    """

    _ws: Workspace

    def _assign(self, view: torch.Tensor, value, dtype=torch.float32) -> None:
        view.copy_(torch.as_tensor(value, dtype=dtype, device=self.device).expand(view.shape))
        self.refresh_derived()

    uav_pos = _state_view(lambda self: self._ws.uav_xy.permute(2, 0, 1), "[B, n, 2] UAV positions (m).")
    obs_pos = _state_view(lambda self: self._ws.obstacle_xy.permute(2, 0, 1), "[B, m, 2] obstacle positions (m).")
    obs_vel = _state_view(lambda self: self._ws.obstacle_vel.permute(2, 0, 1), "[B, m, 2] obstacle velocities (m/s).")
    start_pos = _state_view(lambda self: self._ws.start.permute(2, 0, 1),
                            "[B, n, 2] spawn points (start of the first path segment).")
    waypoints = _state_view(lambda self: self._ws.waypoints[:, :, :2].permute(3, 0, 1, 2),
                            "[B, n, W, 2] pre-planned waypoints; the last one is the target.")

    @property
    def uav_heading(self) -> torch.Tensor:
        """[B, n] UAV headings (rad, in [-π, π)); a copy (the state stores heading + π)."""
        return (self._ws.heading_plus_pi_nb - math.pi).t()

    @uav_heading.setter
    def uav_heading(self, value) -> None:
        value = torch.as_tensor(value, dtype=torch.float32, device=self.device).expand(self.batch_size[0], self.n_uavs)
        self._ws.heading_plus_pi_nb.copy_(torch.remainder(value.t() + math.pi, _TWO_PI))
        self.refresh_derived()

    @property
    def wp_index(self) -> torch.Tensor:
        """[B, n] index of each UAV's current waypoint."""
        return self._ws.wp_index.t()

    @wp_index.setter
    def wp_index(self, value) -> None:
        value = torch.as_tensor(value, dtype=torch.long, device=self.device).clamp(0, self.n_waypoints - 1)
        self._assign(self.wp_index, value, dtype=torch.long)

    @property
    def current_waypoint(self) -> torch.Tensor:
        """[B, n, 2] each UAV's current waypoint (read-only: set ``wp_index`` or ``waypoints``)."""
        return self._ws.current_wp_xy.permute(2, 0, 1)

    @property
    def arrived(self) -> torch.Tensor:
        """[B, n] bool: UAVs that reached their final target (they hover and leave the checks); a copy."""
        return self._ws.arrived.t() > 0.5

    @arrived.setter
    def arrived(self, value) -> None:
        self._assign(self._ws.arrived.t(), torch.as_tensor(value, dtype=torch.bool, device=self.device).float())

    @property
    def uav_speed_scale(self) -> torch.Tensor:
        """[B, n] factor on each UAV's step length ``uav_speed · dt`` (1 after a reset); a copy.

        For hand-built scenarios whose UAVs fly different speeds (0: the UAV holds its
        position, still turning by its action). The swept distances, collisions, arrivals
        and the path length use the scaled step.
        """
        return self._ws.speed_scale.view(self.n_uavs, -1).t().clone()

    @uav_speed_scale.setter
    def uav_speed_scale(self, value) -> None:
        value = torch.as_tensor(value, dtype=torch.float32, device=self.device).expand(self.batch_size[0], self.n_uavs)
        if not bool(torch.isfinite(value).all()) or bool((value < 0).any()):
            raise ValueError(f"uav_speed_scale={value.tolist()} is invalid; allowed: finite numbers >= 0, shape [B, n]")
        self._ws.speed_scale.view(self.n_uavs, -1).copy_(value.t())
        self._ws.speed_scaled = True
        self.refresh_derived()

    @property
    def step_count(self) -> torch.Tensor:
        """[B] steps taken in the current episode."""
        return self._metric["steps"]

    @step_count.setter
    def step_count(self, value) -> None:
        value = torch.as_tensor(value, dtype=torch.long, device=self.device)
        self._metric["steps"] = value.expand(self.batch_size[0]).clone()
        self._scalar.forget_metrics()

    @property
    def metric(self) -> dict[str, torch.Tensor]:
        """The running metrics of the current episodes, B first (a new dict of the current tensors)."""
        return dict(self._metric)

    def refresh_derived(self) -> None:
        """Recompute every derived table (segment directions, current targets, displacements, masks)."""
        self._ws.refresh_derived()

    def get_state(self) -> SwarmState:
        """A copy of the whole simulator state, B first."""
        return SwarmState(
            uav_pos=self.uav_pos.clone(), uav_heading=self.uav_heading, start_pos=self.start_pos.clone(),
            waypoints=self.waypoints.clone(), wp_index=self.wp_index.clone(), arrived=self.arrived,
            obs_pos=self.obs_pos.clone(), obs_vel=self.obs_vel.clone(), steps=self.step_count.clone(),
        )

    def set_state(self, state: SwarmState) -> None:
        """Put ``state`` into every environment (the running metrics other than ``steps`` stay as they are)."""
        ws, dev = self._ws, self.device
        for view, value in ((self.uav_pos, state.uav_pos), (self.start_pos, state.start_pos),
                            (self.waypoints, state.waypoints), (self.obs_pos, state.obs_pos),
                            (self.obs_vel, state.obs_vel)):
            view.copy_(value.to(dev))
        ws.heading_plus_pi_nb.copy_(torch.remainder(state.uav_heading.to(dev).t() + math.pi, _TWO_PI))
        self.wp_index.copy_(state.wp_index.to(dev))
        ws.arrived.t().copy_(state.arrived.to(dev))
        self.refresh_derived()
        self.step_count = state.steps

    def _snapshot(self) -> list:
        ws = self._ws
        bufs = [ws.objects, ws.heading_plus_pi, ws.wp_index, ws.arrived]
        return [[b.clone() for b in bufs], dict(self._metric)]

    def _restore(self, snap: list, keep: torch.Tensor) -> None:
        """Put the environments where ``keep`` [B] is True back to ``snap``."""
        ws = self._ws
        bufs, metric = snap
        for cur, old in zip([ws.objects, ws.heading_plus_pi, ws.wp_index, ws.arrived], bufs):
            cur.copy_(torch.where(keep, old, cur))
        ws.refresh_arrival()
        for k, old in metric.items():
            cur = self._metric[k]
            self._metric[k] = torch.where(keep.view(-1, *([1] * (cur.ndim - 1))), old, cur)
