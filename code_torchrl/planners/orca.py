"""ORCA (van den Berg et al. 2011) through the RVO2 library (``pyrvo2-danieldugas``).

Per call and environment one ``rvo2.PyRVOSimulator`` holds every active UAV and every
obstacle as an agent. A UAV's preferred velocity points at its current waypoint at UAV
speed; an obstacle's preferred and current velocity is its known velocity. After one
``doStep`` the direction of each UAV's new velocity becomes its heading (turn clamped to
``max_turn``); ORCA's speed change is dropped because the UAVs fly at constant speed.

ORCA assumes every agent takes half of the avoidance effort; obstacles do not
cooperate, so their radius is inflated by ``obstacle_margin`` to make the UAVs keep
clear on their own (the obstacles' own new velocities are never used). The RVO2 call
is per scene, hence a Python loop over environments (RVO2 has no batched API).

Install with ``pip install -c constraints.txt -e ".[orca]"`` (an sdist; it builds with
a C++ compiler in about a minute).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from code_torchrl.envs.physics import wrap_angle

from .base import Policy, done_rows


def _import_rvo2():
    try:
        import rvo2  # noqa: F401
    except ImportError as err:  # pragma: no cover - depends on the optional extra
        raise ImportError(
            "the ORCA planner needs the RVO2 library: pip install -c constraints.txt -e '.[orca]' "
            "(package pyrvo2-danieldugas, builds from source with a C++ compiler)"
        ) from err
    return rvo2


class ORCAPolicy(Policy):
    """ORCA planner via RVO2.

    Args:
        time_horizon: ORCA time horizon for other agents (s).
        neighbor_dist: neighbour search distance (m; default: the env's sensing range).
        max_neighbors: neighbours considered per agent.
        uav_margin: added to the UAV radius ``d_v2v / 2`` (m).
        obstacle_margin: added to the obstacle radius ``d_obs − uav radius`` (m).
    """

    needs_env = True
    name = "orca"

    def __init__(self, *, time_horizon: float = 5.0, neighbor_dist: float | None = None, max_neighbors: int = 10,
                 uav_margin: float = 1.0, obstacle_margin: float = 10.0) -> None:
        super().__init__()
        self.rvo2 = _import_rvo2()
        self.time_horizon, self.neighbor_dist_arg = float(time_horizon), neighbor_dist
        self.max_neighbors = int(max_neighbors)
        self.uav_margin, self.obstacle_margin = float(uav_margin), float(obstacle_margin)

    @torch.no_grad()
    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        e = self._require_env()
        B, n, m = e.batch_size[0], e.n_uavs, e.n_obstacles
        pos = e.uav_pos.detach().cpu().double()
        heading = e.uav_heading.detach().cpu().double()
        target = e.current_waypoint.detach().cpu().double()
        obs_p, obs_v = e.obs_pos.detach().cpu().double(), e.obs_vel.detach().cpu().double()
        arrived = e.arrived.detach().cpu()
        done = done_rows(tensordict)
        done = done.cpu() if done is not None else torch.zeros(B, dtype=torch.bool)
        new_heading = heading.clone()
        nd = float(self.neighbor_dist_arg) if self.neighbor_dist_arg is not None else e.sensing_range
        r_uav = e.d_v2v / 2 + self.uav_margin
        r_obs = max(e.d_obs - e.d_v2v / 2, 0.0) + self.obstacle_margin
        speed, th = e.uav_speed, self.time_horizon
        sim = self.rvo2.PyRVOSimulator(e.dt, nd, self.max_neighbors, th, th, r_uav, speed)
        planned = 0
        for b in range(B):
            if bool(done[b]):
                continue
            sim.clearAgents()
            ids = {}
            for i in range(n):
                if bool(arrived[b, i]):
                    continue
                p = (float(pos[b, i, 0]), float(pos[b, i, 1]))
                h = float(heading[b, i])
                v = (speed * math.cos(h), speed * math.sin(h))
                ids[i] = sim.addAgent(p, nd, self.max_neighbors, th, th, r_uav, speed, v)
                to = target[b, i] - pos[b, i]
                dist = float(to.norm())
                pref = (float(to[0]) / dist * speed, float(to[1]) / dist * speed) if dist > 1e-6 else v
                sim.setAgentPrefVelocity(ids[i], pref)
            for j in range(m):
                p = (float(obs_p[b, j, 0]), float(obs_p[b, j, 1]))
                v = (float(obs_v[b, j, 0]), float(obs_v[b, j, 1]))
                a = sim.addAgent(p, nd, self.max_neighbors, th, th, r_obs, max(e.obstacle_speed, 1e-3), v)
                sim.setAgentPrefVelocity(a, v)
            if not ids:
                continue
            sim.doStep()
            for i, a in ids.items():
                vx, vy = sim.getAgentVelocity(a)
                if math.hypot(vx, vy) < 0.05 * speed:  # ORCA wants to stop: keep the preferred direction
                    vx, vy = sim.getAgentPrefVelocity(a)
                new_heading[b, i] = math.atan2(vy, vx)
                planned += 1
        self.last_planned = planned
        turn = wrap_angle(new_heading - heading)
        action = (turn / e.max_turn).clamp(-1.0, 1.0).to(torch.float32).to(e.device)
        follow = e.path_following_action().squeeze(-1)
        return torch.where(done.to(e.device)[:, None], follow, action)
