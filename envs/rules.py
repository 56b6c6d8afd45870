"""The rules of the swarm avoidance task, written once and for reading.

What one step does (turn, fly, swept collisions, rewards, waypoints and arrival, the end
of an episode) and what each UAV observes, on batch-first tensors of any batch size.
:class:`~code_torchrl.envs.swarm.SwarmAvoidanceEnv` runs the same rules through two fast
backends, the batched kernel (``envs/kernel.py``) and the B = 1 kernel in plain Python
floats (``envs/_scalar.py``); ``tests/test_env_regression.py`` checks both against
:meth:`TaskRules.step` on random states and on whole episodes. ``docs/environment.md``
explains the rules, ``docs/extending.md`` how to add a reward mode.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable

import torch

from .physics import swept_distance, unit, wrap_angle

TeamReward = Callable[[torch.Tensor], torch.Tensor]

#: The team reward from the UAVs' own rewards r_i ``[..., n]`` → ``[...]`` (``reward=`` of the env).
REWARD_MODES: dict[str, TeamReward] = {
    "ave": lambda r: r.mean(-1),  # the paper's r_ave
    "min": lambda r: r.amin(-1),  # the paper's r_min
}
REWARD_DIRECTIONS = ("target", "original")  # what r_i compares the flown direction with
LEAVE_ARENA = ("truncate", "terminate")
TIMEOUTS = ("truncate", "terminate")


def register_reward_mode(name: str, team: TeamReward) -> None:
    """Add a team reward mode from outside this file (the kernels run it through their generic path)."""
    if not isinstance(name, str) or not name or name in REWARD_MODES:
        raise ValueError(f"register_reward_mode: name={name!r} is invalid; allowed: a new, non-empty name "
                         f"(taken: {' | '.join(REWARD_MODES)})")
    if not callable(team):
        raise ValueError(f"register_reward_mode: team={team!r} is invalid; allowed: a function of r_i [..., n]")
    REWARD_MODES[name] = team


@dataclass
class SwarmState:
    """What the simulation carries from one step to the next, batch first (B environments)."""

    uav_pos: torch.Tensor  # [B, n, 2] m
    uav_heading: torch.Tensor  # [B, n] rad
    start_pos: torch.Tensor  # [B, n, 2] spawn points, where the first path segment starts
    waypoints: torch.Tensor  # [B, n, W, 2]; the last one is the target
    wp_index: torch.Tensor  # [B, n] int64, the current waypoint
    arrived: torch.Tensor  # [B, n] bool
    obs_pos: torch.Tensor  # [B, m, 2] m
    obs_vel: torch.Tensor  # [B, m, 2] m/s
    steps: torch.Tensor  # [B] int64, steps taken in the episode

    def _at_index(self, points: torch.Tensor) -> torch.Tensor:
        index = self.wp_index[..., None, None].expand(*self.wp_index.shape, 1, 2)
        return points.gather(2, index).squeeze(2)

    def target(self) -> torch.Tensor:
        """[B, n, 2] each UAV's current waypoint."""
        return self._at_index(self.waypoints)

    def path_direction(self) -> torch.Tensor:
        """[B, n, 2] unit direction of the current path segment (the paper's "original velocity")."""
        previous = self._at_index(torch.cat([self.start_pos.unsqueeze(2), self.waypoints], 2))
        segment = self.target() - previous
        return segment / segment.norm(dim=-1, keepdim=True).clamp_min(1e-6)


@dataclass
class Observation:
    """What the UAVs and a centralised critic see (layout: ``docs/environment.md``)."""

    observation: torch.Tensor  # [B, n, V, 4, 2]
    visible: torch.Tensor  # [B, n, V] bool
    state: torch.Tensor  # [B, 6n + 4m (+ 1)]


@dataclass
class StepResult:
    """The outputs of one step, and what the running metrics add up."""

    seen: Observation  # after the step
    individual_reward: torch.Tensor  # [B, n] r_i
    team_reward: torch.Tensor  # [B]
    terminated: torch.Tensor  # [B] bool
    truncated: torch.Tensor  # [B] bool
    collision: torch.Tensor  # [B] bool
    success: torch.Tensor  # [B] bool
    min_dist_u2u: torch.Tensor  # [B] smallest swept UAV–UAV distance of the step (m)
    min_dist_u2o: torch.Tensor  # [B] smallest swept UAV–obstacle distance of the step (m)
    flown: torch.Tensor  # [B, n] m
    abs_turn: torch.Tensor  # [B, n] rad


@dataclass(frozen=True)
class TaskRules:
    """The task's parameters (the arguments of ``SwarmAvoidanceEnv`` of the same names, which set
    their defaults); the methods are the rules."""

    arena: tuple[float, float]  # width (x), length (y), m
    dt: float
    max_steps: int
    uav_speed: float
    sensing_range: float
    fov_deg: float
    d_obs: float
    d_v2v: float
    target_radius: float
    max_turn: float  # rad
    reward: str  # a key of REWARD_MODES
    reward_direction: str
    leave_arena: str
    timeout: str
    absorbing_success: bool
    r_energy: float
    observe_time: bool
    r_collide: float
    r_target: float
    r_exit: float

    @property
    def no_pair(self) -> float:
        """The minimum distance reported when there is no pair to measure: the arena diagonal."""
        return math.hypot(*self.arena)

    @property
    def cos_half_fov(self) -> float:
        """Cosine of half the sensor's aperture; -2 (everything passes) for a full circle."""
        return math.cos(math.radians(min(self.fov_deg, 359.999) / 2)) if self.fov_deg < 360 else -2.0

    # ------------------------------------------------------------------ distances
    def smallest(self, distances: torch.Tensor) -> torch.Tensor:
        """[B] the smallest of ``distances`` [B, ...] (+inf marks a pair left out), ``no_pair`` if none."""
        if distances[0].numel() == 0:
            return torch.full(distances.shape[:1], self.no_pair, device=distances.device)
        least = distances.flatten(1).amin(1)
        return torch.where(torch.isfinite(least), least, torch.full_like(least, self.no_pair))

    def spawn_distances(self, uav_pos: torch.Tensor, obs_pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Smallest UAV–UAV and UAV–obstacle distances [B] where an episode starts (nothing moves yet)."""
        n, m = uav_pos.shape[1], obs_pos.shape[1]
        none = torch.full(uav_pos.shape[:1], float("inf"), device=uav_pos.device)
        if n > 1:
            self_pairs = torch.diag(torch.full((n,), float("inf"), device=uav_pos.device))
            d_uu = ((uav_pos[:, :, None] - uav_pos[:, None]).square().sum(-1) + self_pairs).flatten(1).amin(1)
        else:
            d_uu = none
        d_uo = (uav_pos[:, :, None] - obs_pos[:, None]).square().sum(-1).flatten(1).amin(1) if m else none
        both = torch.nan_to_num(torch.stack([d_uu, d_uo]).sqrt(), posinf=self.no_pair)
        return both[0], both[1]

    def swept(self, p_a: torch.Tensor, v_a: torch.Tensor, p_b: torch.Tensor, v_b: torch.Tensor) -> torch.Tensor:
        """:func:`~code_torchrl.envs.physics.swept_distance` over one step of this task (``dt``)."""
        return swept_distance(p_a, v_a, p_b, v_b, self.dt)

    def swept_distances(self, s: SwarmState, uav_vel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Swept UAV–UAV [B, n, n] and UAV–obstacle [B, n, m] distances over the step; +inf for the pairs
        left out (a UAV with itself, arrived UAVs)."""
        return self._swept_pairs(s.uav_pos, uav_vel, s.obs_pos, s.obs_vel, ~s.arrived)

    def _swept_pairs(self, uav_pos: torch.Tensor, uav_vel: torch.Tensor, obs_pos: torch.Tensor, obs_vel: torch.Tensor,
                     active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`swept_distances` on tensors with any leading dimensions ``[..., n(, 2)]``, ``[..., m, 2]``."""
        d_uo = swept_distance(uav_pos[..., :, None, :], uav_vel[..., :, None, :], obs_pos[..., None, :, :],
                              obs_vel[..., None, :, :], self.dt)
        d_uo = torch.where(active[..., :, None], d_uo, torch.inf)
        d_uu = swept_distance(uav_pos[..., :, None, :], uav_vel[..., :, None, :], uav_pos[..., None, :, :],
                              uav_vel[..., None, :, :], self.dt)
        n = uav_pos.shape[-2]
        checked = active[..., :, None] & active[..., None, :] & ~torch.eye(n, dtype=torch.bool, device=d_uu.device)
        return torch.where(checked, d_uu, torch.inf), d_uo

    def step_margins(self, state: torch.Tensor, action: torch.Tensor, n_obstacles: int) -> torch.Tensor:
        """[..., n, 2] how far each UAV's swept path of the step taken with ``action`` [..., n] from the
        global ``state`` [..., S] (:meth:`observe`'s layout) stays outside the safety distances, in metres:
        (nearest UAV − ``d_v2v``, nearest obstacle − ``d_obs``); negative is a collision, ``no_pair``
        where there is nothing to meet. Differentiable in ``action`` (the critic's view of the cliff)."""
        lead = torch.broadcast_shapes(state.shape[:-1], action.shape[:-1])
        state, action = state.expand(*lead, state.shape[-1]), action.expand(*lead, action.shape[-1])
        uav_pos, heading, active, obs_pos, obs_vel = self.decode_state(state, action.shape[-1], n_obstacles)
        _, _, uav_vel = self._fly(heading, action, active)
        d_uu, d_uo = self._swept_pairs(uav_pos, uav_vel, obs_pos, obs_vel, active)
        nearest = [d.amin(-1) if d.shape[-1] else torch.full_like(heading, torch.inf) for d in (d_uu, d_uo)]
        margins = torch.stack([nearest[0] - self.d_v2v, nearest[1] - self.d_obs], -1)
        return margins.clamp_max(self.no_pair)

    def _fly(self, heading: torch.Tensor, action: torch.Tensor, active: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(turn, new heading, velocity [..., n, 2]) for turning by ``action`` · ``max_turn`` (clamped to
        [-1, 1]); UAVs that are not ``active`` (arrived) hover and ignore their actions."""
        turn = action.clamp(-1.0, 1.0) * self.max_turn * active
        heading = wrap_angle(heading + turn)
        return turn, heading, unit(heading) * self.uav_speed * active.unsqueeze(-1)

    # ------------------------------------------------------------------ rewards
    def individual_reward(self, s: SwarmState, flown: torch.Tensor, turn: torch.Tensor) -> torch.Tensor:
        """r_i [B, n]: cosine of the flown direction ``flown`` [B, n, 2] with the reference direction
        (to the current target, or along the path), 1 once arrived, minus the energy of the turn."""
        if self.reward_direction == "target":
            to_target = s.target() - s.uav_pos
            reference = to_target / to_target.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        else:
            reference = s.path_direction()
        alignment = torch.where(s.arrived, torch.ones_like(turn), (flown * reference).sum(-1))
        return alignment - self.r_energy * turn.abs()

    def team_reward(self, r_i: torch.Tensor, collision: torch.Tensor, success: torch.Tensor, left: torch.Tensor,
                    steps: torch.Tensor) -> torch.Tensor:
        """[B]: the reward mode over r_i, the collision, success and exit terms; with ``absorbing_success``
        the success step also pays the arrived swarm's 1 per step up to the horizon."""
        team = REWARD_MODES[self.reward](r_i) + self.r_collide * collision + self.r_target * success
        team = team + self.r_exit * left
        if self.absorbing_success:
            team = team + success * (self.max_steps - steps)
        return team

    # ------------------------------------------------------------------ waypoints and the end of an episode
    def reached(self, s: SwarmState, uav_vel: torch.Tensor) -> torch.Tensor:
        """[B, n] bool: the UAV's swept path came within ``target_radius`` of its current waypoint, or, for an
        intermediate waypoint, the UAV passed it (it lies behind along the path segment)."""
        target = s.target()
        near = swept_distance(s.uav_pos, uav_vel, target, torch.zeros_like(target), self.dt) <= self.target_radius
        passed = ((s.uav_pos + uav_vel * self.dt - target) * s.path_direction()).sum(-1) >= 0
        last = s.wp_index >= s.waypoints.shape[2] - 1
        return ~s.arrived & (near | (passed & ~last))

    def left_arena(self, s: SwarmState) -> torch.Tensor:
        """[B] bool: a UAV that has not arrived is outside the arena."""
        outside = ((s.uav_pos < 0) | (s.uav_pos > torch.tensor(self.arena, device=s.uav_pos.device))).any(-1)
        return (outside & ~s.arrived).any(1)

    def outcome(self, steps: torch.Tensor, collision: torch.Tensor, success: torch.Tensor,
                left: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(terminated, truncated) [B]: a collision or success terminates; the horizon and leaving the
        arena truncate, or terminate as ``timeout`` / ``leave_arena`` say."""
        timed_out = steps >= self.max_steps
        terminated = collision | success
        if self.timeout == "terminate":
            terminated = terminated | timed_out
        if self.leave_arena == "terminate":
            terminated = terminated | left
        return terminated, ~terminated & (timed_out | left)

    # ------------------------------------------------------------------ observation
    def observe(self, s: SwarmState) -> Observation:
        """Each UAV's rows (itself, the other UAVs, the obstacles) and the global state."""
        B, n, _ = s.uav_pos.shape
        m = s.obs_pos.shape[1]
        scale = torch.tensor(self.arena, device=s.uav_pos.device)
        heading = unit(s.uav_heading)
        velocity = heading * (~s.arrived).unsqueeze(-1)  # / uav_speed: hovering once arrived
        obstacle_velocity = s.obs_vel / self.uav_speed
        rows = torch.tensor([[i] + [j for j in range(n + m) if j != i] for i in range(n)], device=s.uav_pos.device)
        rel = torch.cat([s.uav_pos, s.obs_pos], 1)[:, rows] - s.uav_pos.unsqueeze(2)  # [B, n, V, 2]
        dist = rel.norm(dim=-1)
        present = torch.cat([~s.arrived, torch.ones(B, m, dtype=torch.bool, device=rel.device)], 1)[:, rows]
        in_view = (rel * heading.unsqueeze(2)).sum(-1) >= self.cos_half_fov * dist
        visible = (dist <= self.sensing_range) & in_view & present
        visible[:, :, 0] = True  # the ego row
        obs = torch.zeros(B, n, n + m, 4, 2, device=rel.device)
        obs[:, :, 1:, 0] = rel[:, :, 1:] / self.sensing_range
        obs[:, :, :, 1] = torch.cat([velocity, obstacle_velocity], 1)[:, rows]
        obs[:, :, 0, 0] = s.uav_pos / scale
        obs[:, :, 0, 2] = (s.target() - s.uav_pos) / scale
        obs[:, :, 0, 3] = s.path_direction()
        obs = obs * visible[..., None, None]
        parts = [s.uav_pos / scale, velocity, s.target() / scale, s.obs_pos / scale, obstacle_velocity]
        state = torch.cat([p.flatten(1) for p in parts], 1)
        if self.observe_time:
            state = torch.cat([state, (1 - s.steps / self.max_steps).unsqueeze(1)], 1)
        return Observation(obs, visible, state)

    def decode_state(self, state: torch.Tensor, n: int, m: int
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The inverse of :meth:`observe`'s global state [..., S] for the physics of a step: UAV positions
        [..., n, 2], headings [..., n] (0 for an arrived UAV, which hovers), active [..., n] bool,
        obstacle positions and velocities [..., m, 2] in metres and m/s."""
        scale = torch.tensor(self.arena, device=state.device, dtype=state.dtype)
        parts = state[..., : 6 * n + 4 * m].split([2 * n, 2 * n, 2 * n, 2 * m, 2 * m], -1)
        uav_pos, velocity, _, obs_pos, obs_vel = (p.unflatten(-1, (-1, 2)) for p in parts)
        heading, active = self.heading_of(velocity)
        return uav_pos * scale, heading, active, obs_pos * scale, obs_vel * self.uav_speed

    @staticmethod
    def heading_of(velocity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(heading [...], active [...] bool) of an observed UAV velocity [..., 2] (in UAV speeds): a unit
        heading vector while flying, zero once arrived (the heading is then 0)."""
        active = velocity.square().sum(-1) > 0.25
        return torch.atan2(velocity[..., 1], velocity[..., 0]), active

    # ------------------------------------------------------------------ one step
    def step(self, s: SwarmState, action: torch.Tensor) -> tuple[SwarmState, StepResult]:
        """Turn by ``action`` [B, n] · ``max_turn`` (clamped to [-1, 1]), fly straight for ``dt``, then judge."""
        active = ~s.arrived  # arrived UAVs hover and ignore their actions
        turn, heading, uav_vel = self._fly(s.uav_heading, action, active)
        flown = unit(heading)
        d_uu, d_uo = self.swept_distances(s, uav_vel)
        collision = (d_uu < self.d_v2v).flatten(1).any(1) | (d_uo < self.d_obs).flatten(1).any(1)
        r_i = self.individual_reward(s, flown, turn)
        reached = self.reached(s, uav_vel)
        last = s.wp_index >= s.waypoints.shape[2] - 1
        after = replace(
            s, uav_pos=s.uav_pos + uav_vel * self.dt, uav_heading=heading, obs_pos=s.obs_pos + s.obs_vel * self.dt,
            wp_index=s.wp_index + (reached & ~last).long(), arrived=s.arrived | (reached & last), steps=s.steps + 1,
        )
        success = after.arrived.all(1) & ~collision
        left = self.left_arena(after)
        terminated, truncated = self.outcome(after.steps, collision, success, left)
        return after, StepResult(
            seen=self.observe(after), individual_reward=r_i,
            team_reward=self.team_reward(r_i, collision, success, left, after.steps),
            terminated=terminated, truncated=truncated, collision=collision, success=success,
            min_dist_u2u=self.smallest(d_uu), min_dist_u2o=self.smallest(d_uo),
            flown=self.uav_speed * self.dt * active, abs_turn=turn.abs(),
        )

    @staticmethod
    def add_up(metrics: dict[str, torch.Tensor], r: StepResult) -> dict[str, torch.Tensor]:
        """The running metrics of the episodes (``docs/environment.md``, "Metrics") after step result ``r``."""
        return {
            "min_dist_u2o": torch.minimum(metrics["min_dist_u2o"], r.min_dist_u2o),
            "min_dist_u2u": torch.minimum(metrics["min_dist_u2u"], r.min_dist_u2u),
            "collision": metrics["collision"] | r.collision, "success": metrics["success"] | r.success,
            "path_length": metrics["path_length"] + r.flown, "energy": metrics["energy"] + r.abs_turn,
            "episode_reward": metrics["episode_reward"] + r.team_reward, "steps": metrics["steps"] + 1,
        }
