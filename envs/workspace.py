"""The batched kernel's memory: the simulator state and every intermediate, preallocated batch-last.

The state is stored ``[objects, channels, B]`` so that every elementwise operation runs
over one contiguous batch dimension, and broadcasting over objects never lands in the
innermost dimension (``envs/kernel.py`` says how the step uses it). Names end in ``_t``
for a transposed, batch-first view of the tensor of the same name. Masks are float 0/1
tensors: on the CPU, reading bool tensors in ``where``/``masked_fill``/bool→float
conversions is an order of magnitude slower than float arithmetic. Constants are 0-dim
tensors: an operation with a Python number wraps and converts it on every call, which at
small batch sizes costs more than the operation itself. At B = 256, 512, 1024, ... a table's rows
lie :func:`batch_stride` apart instead of B (each table a ``[..., :B]`` view of ``[..., B + 16]``
memory), so that one environment's numbers do not all share one offset within their pages.
"""
from __future__ import annotations

import math

import torch

from .rules import TaskRules


def batch_stride(B: int) -> int:
    """The distance between a table's rows: B, or B + 16 where 4·B bytes is a multiple of 1 KB (B = 256,
    512, 1024, ...). Rows a multiple of 4 KB apart put every number of an environment at the same offset in
    its page, and a read behind a write at the same offset in another page stalls until the write is done
    (4K aliasing): the compiled step took 15 % longer per environment at B = 1024 and 2048 than at 1000,
    1040 and 2000."""
    return B + 16 if B >= 256 and B % 256 == 0 else B


def observation_rows(n: int, V: int) -> torch.Tensor:
    """[n, V] object index of each UAV's observation rows: itself first, then the others in order."""
    return torch.tensor([[i] + [j for j in range(V) if j != i] for i in range(n)], dtype=torch.long)


class Workspace:
    """Preallocated batch-last state and scratch tensors of ``B`` environments, with their views.

    Pair tensors are column-major, ``[V, n, ..., B]``: column j < V−1 is UAV i's
    observation row j + 1 (the other UAVs, then the obstacles), column V−1 its own
    current target.
    """

    def __init__(self, rules: TaskRules, n: int, m: int, W: int, B: int, device: torch.device) -> None:
        V = n + m
        K = V - 1  # other objects seen by each UAV
        S = 6 * n + 4 * m + int(rules.observe_time)
        self.batch, self.n_objects, self.n_waypoints = B, V, W
        self.dt, self.uav_speed = rules.dt, rules.uav_speed
        f32 = dict(dtype=torch.float32, device=device)
        stride = batch_stride(B)

        def table(fill: float, *shape: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            """A table [..., B] (its rows ``stride`` apart, :func:`batch_stride`) filled with ``fill``."""
            if len(shape) < 2 or stride == B:
                return torch.full(shape, fill, dtype=dtype, device=device)
            return torch.full((*shape[:-1], stride), fill, dtype=dtype, device=device)[..., :B]

        z = lambda *s: table(0.0, *s)  # noqa: E731
        speed_dt = rules.uav_speed * rules.dt
        consts = dict(
            max_turn=rules.max_turn, speed_dt=speed_dt, inv_speed_dt=1.0 / speed_dt,
            inv_range=1.0 / rules.sensing_range, range2=rules.sensing_range ** 2, cos_half_fov=rules.cos_half_fov,
            target_r2=rules.target_radius ** 2, inv_n=1.0 / n, zero=0.0, one=1.0, half=0.5, two_pi=2 * math.pi,
        )
        self.const = {k: torch.tensor(v, **f32) for k, v in consts.items()}
        self.one_long = torch.tensor(1, dtype=torch.long, device=device)
        self.max_steps = torch.tensor(rules.max_steps, dtype=torch.long, device=device)
        rows = observation_rows(n, V)
        targets = torch.arange(V, V + n, dtype=torch.long).unsqueeze(1)
        # rows of `objects` gathered column-major [V, n]: every UAV's other objects, then its own target
        self.pair_rows = torch.cat([rows[:, 1:], targets], dim=1).t().flatten().to(device)
        self.other_rows = rows[:, 1:].t().flatten().to(device)

        # ---------------------------------------------------------------- state
        # x, y, dx, dy (displacement over the step) of the UAVs, the obstacles, each UAV's current target (dx = dy = 0)
        self.objects = z(V + n, 4, B)
        self.objects_xy, self.objects_disp = self.objects[:, :2], self.objects[:, 2:]
        self.uav_xy, self.uav_disp = self.objects[:n, :2], self.objects[:n, 2:]
        self.uav_rows = self.objects[:n].unsqueeze(0)  # [1, n, 4, B]
        self.obstacle_xy, self.obstacle_disp = self.objects[n:V, :2], self.objects[n:V, 2:]
        self.target_xy = self.objects[V:, :2]
        self.heading_plus_pi = z(n, 1, B)  # heading + π, in [0, 2π)
        self.heading_plus_pi_nb = self.heading_plus_pi.view(n, B)
        self.start = z(n, 2, B)
        self.waypoints = z(n, W, 4, B)  # waypoint x, y and unit direction of the segment ending there
        self.wp_index = table(0, n, B, dtype=torch.long)
        self.wp_index_gather = self.wp_index.view(n, 1, 1, B).expand(n, 1, 4, B)
        self.current_wp = z(n, 1, 4, B)  # current waypoint (x, y, ux, uy)
        self.current_wp_xy, self.path_dir = self.current_wp[:, 0, :2], self.current_wp[:, 0, 2:]
        self.wp_not_last = z(n, B)  # 1: the current waypoint is an intermediate one
        self.arrived = z(n, B)  # 1: arrived
        self.active = table(1.0, n, B)  # 1 − arrived
        self.active_3d = self.active.unsqueeze(1)
        self.turn_scale = z(n, B)  # max_turn · active
        self.step_length = z(n, 1, B)  # speed · dt · active (· speed_scale once set)
        # per-UAV factor on the step length, 1 unless set through ``uav_speed_scale`` (hand-built
        # scenarios whose UAVs fly different speeds); the flag keeps the default path untouched
        self.speed_scale = table(1.0, n, 1, B)
        self.speed_scaled = False
        self.step_length_t = self.step_length.view(n, B).t()
        self.present = table(1.0, V, B)  # sensed at all (arrived UAVs are not)
        self.present_uav = self.present[:n]
        self.pair_penalty = z(V, B)  # +inf for arrived UAVs: their pairs leave the checks
        self.pair_penalty_uav, self.pair_penalty_ego = self.pair_penalty[:n], self.pair_penalty[:n].unsqueeze(0)
        self.obstacle_vel = z(m, 2, B)

        # ---------------------------------------------------------------- scratch
        # At B = 1024 the step's working set decides its speed (it has to stay within
        # the L2 cache), so the pair-sized temporaries share three regions, each reused
        # in place by consecutive phases of the step (see ``envs/kernel.py``).
        self.action = z(n, B)
        self.action_t = self.action.t()
        self.turn, self.abs_turn = z(n, B), z(n, B)
        self.abs_turn_t = self.abs_turn.t()
        self.heading_unit = z(n, 2, B)
        self.heading_unit_ego = self.heading_unit.unsqueeze(0)
        # region `pairs` [V, n, 4, B]: gathered rows, then (rel position, rel displacement);
        # the rel positions are advanced in place to the positions after the move
        self.pairs = z(V, n, 4, B)
        self.pairs_rows = self.pairs.view(V * n, 4, B)
        self.rel_pos, self.rel_disp = self.pairs[:, :, :2], self.pairs[:, :, 2:]
        self.pairs_xy = self.pairs.view(V, n, 2, 2, B)
        self.rel_disp_b = self.rel_disp.unsqueeze(2)
        self.to_target = self.pairs[K, :, :2]  # target − position: before the move, then after it
        self.rel_pos_others = self.pairs[:K, :, :2]
        self.rel_disp_others = self.pairs[:K, :, 2:]
        # region `products` [V, n, 2, 2, B]: products → dot products → τ; then the closest-approach
        # vectors → squared swept distances; in the observation the visibility temporaries
        flat = z(max(4 * V, 5 * K) * n, B)
        self.products = flat[: 4 * V * n].view(V, n, 2, 2, B)
        self.products_x, self.products_y = self.products[:, :, :, 0], self.products[:, :, :, 1]
        self.tau, self.disp_sq = self.products[:, :, 0, 0], self.products[:, :, 1, 0]  # rel·rm → τ, rm·rm
        self.tau_b = self.tau.unsqueeze(2)
        self.closest = self.products[:, :, :, 1]  # closest-approach vectors (x, y)
        self.closest_x, self.closest_y = self.products[:, :, 0, 1], self.products[:, :, 1, 1]  # → squared distances
        self.dist2_others, self.dist2_target = self.closest_x[:K], self.closest_x[K]
        kn = K * n
        self.sq_others = flat[: 2 * kn].view(K, n, 2, B)
        self.sq_others_x, self.sq_others_y = self.sq_others[:, :, 0], self.sq_others[:, :, 1]
        self.dist2_now, self.bearing_dot, self.fov_bound = (flat[(2 + i) * kn: (3 + i) * kn].view(K, n, B)
                                                            for i in range(3))
        # region `masks` 4 × [K, n, B]: penalties and masked distances, then visibility weights
        self.masks = z(4, K, n, B)
        self.penalty_others_rows = self.masks[0].view(K * n, B)
        self.penalty_others, self.penalty_pairs, self.dist2_checked = self.masks[0], self.masks[1], self.masks[2]
        self.dist2_checked_uu = self.dist2_checked[: n - 1].view((n - 1) * n, B)
        self.dist2_checked_uo = self.dist2_checked[n - 1:].view(m * n, B)
        self.in_fov, self.present_others, self.pos_weight, self.vel_weight = (self.masks[0], self.masks[1],
                                                                              self.masks[2], self.masks[3])
        self.present_others_rows = self.present_others.view(K * n, B)
        self.pos_weight_b, self.vel_weight_b = self.pos_weight.unsqueeze(2), self.vel_weight.unsqueeze(2)
        self.min_dist2 = table(float("inf"), 2, B)  # UAV–UAV, UAV–obstacle
        self.min_dist2_uu, self.min_dist2_uo = self.min_dist2[0], self.min_dist2[1]
        self.min_dist = z(2, B)
        self.min_dist_uu, self.min_dist_uo = self.min_dist[0], self.min_dist[1]
        self.hits = z(2, B)
        (self.hit, self.success, self.terminated,
         self.ended, self.left_arena, self.all_arrived) = (z(B) for _ in range(6))
        self.terminated_1, self.ended_1 = self.terminated.view(B, 1), self.ended.view(B, 1)
        self.vec2 = z(n, 2, B)
        self.vec2_x, self.vec2_y = self.vec2[:, 0], self.vec2[:, 1]
        self.uav_disp_ego = self.uav_disp.unsqueeze(0)
        self.target_dot, self.target_norm, self.reward_i = z(n, B), z(n, B), z(n, B)
        self.reward_i_t = self.reward_i.t().unsqueeze(-1)  # [B, n, 1]
        self.team_reward = z(B)
        self.team_reward_t = self.team_reward.view(B, 1, 1).expand(B, n, 1)
        self.near_target, self.passed, self.reached, self.advanced = z(n, B), z(n, B), z(n, B), z(n, B)
        self.past_dot = z(n, B)
        self.below_arena, self.above_arena = z(n, 2, B), z(n, 2, B)
        self.below_arena_rows = self.below_arena.view(2 * n, B)
        self.arena = torch.tensor(rules.arena, **f32).view(1, 2, 1)
        self.inv_arena = 1.0 / self.arena
        # h + π − these = (h, h − π/2)
        self.heading_offsets = torch.tensor([math.pi, 1.5 * math.pi], **f32).view(1, 2, 1)
        self.safety2 = torch.tensor([[rules.d_v2v ** 2], [rules.d_obs ** 2]], **f32)  # squared UAV–UAV, UAV–obstacle

        # ---------------------------------------------------------------- observation and state
        self.visible = z(n, V, B)  # memory in output order (n, V); the ego column stays 1
        self.visible[:, 0] = 1.0
        self.visible_others = self.visible[:, 1:].transpose(0, 1)  # [K, n, B] view: the other objects
        self.visible_t = self.visible.view(n * V, B).t()
        self.observation = z(n, V, 4, 2, B)  # the never-written parts stay zero
        by_row = self.observation.transpose(0, 1)
        self.obs_ego_pos, self.obs_ego_vel, self.obs_ego_target, self.obs_ego_path = (
            self.observation[:, 0, f] for f in range(4))
        self.obs_others_pos, self.obs_others_vel = by_row[1:, :, 0], by_row[1:, :, 1]
        self.observation_t = self.observation.view(n * V * 8, B).t()
        self.state = z(S, B)
        self.state_uav_pos = self.state[: 2 * n].view(n, 2, B)
        self.state_uav_vel = self.state[2 * n: 4 * n].view(n, 2, B)
        self.state_target = self.state[4 * n: 6 * n].view(n, 2, B)
        self.state_obstacle_pos = self.state[6 * n: 6 * n + 2 * m].view(m, 2, B)
        self.state_obstacle_vel = self.state[6 * n + 2 * m: 6 * n + 4 * m].view(m, 2, B)
        self.state_time = self.state[6 * n + 4 * m] if rules.observe_time else None  # [B] share of the horizon left
        self.state_t = self.state.t()

    def refresh_derived(self) -> None:
        """Recompute every derived table (segment directions, current targets, displacements, masks)."""
        nodes = torch.cat([self.start.unsqueeze(1), self.waypoints[:, :, :2]], dim=1)  # [n, W+1, 2, B]
        seg = nodes[:, 1:] - nodes[:, :-1]
        sq = seg * seg  # (|seg| by hand: vector_norm over a middle dim is slow on CPU)
        self.waypoints[:, :, 2:] = seg / (sq[:, :, :1] + sq[:, :, 1:]).sqrt_().clamp_min_(1e-6)
        self.obstacle_disp.copy_(self.obstacle_vel * self.dt)
        self.state_obstacle_vel.copy_(self.obstacle_vel / self.uav_speed)
        self.objects[self.n_objects:, 2:] = 0.0
        self.refresh_arrival()

    def refresh_arrival(self) -> None:
        """Masks and scales that change when a UAV reaches a waypoint or its target."""
        c = self.const
        torch.sub(c["one"], self.arrived, out=self.active)
        torch.mul(self.active, c["max_turn"], out=self.turn_scale)
        torch.mul(self.active_3d, c["speed_dt"], out=self.step_length)
        if self.speed_scaled:
            self.step_length.mul_(self.speed_scale)
        self.present_uav.copy_(self.active)
        torch.div(self.arrived, self.active, out=self.pair_penalty_uav)  # 0 / 1 = 0, 1 / 0 = +inf
        torch.lt(self.wp_index, self.n_waypoints - 1, out=self.wp_not_last)
        torch.gather(self.waypoints, 1, self.wp_index_gather, out=self.current_wp)
        self.target_xy.copy_(self.current_wp_xy)

    def unit_heading(self) -> None:
        """``heading_unit`` ← (cos h, sin h) of the current headings."""
        torch.sub(self.heading_plus_pi, self.heading_offsets, out=self.heading_unit)
        self.heading_unit.cos_()
