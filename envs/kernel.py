"""The batched step: the task's rules (``envs/rules.py``) on the whole batch in a few dozen tensor operations.

How it is made fast (``docs/performance.md`` has the numbers):

- The state lives batch-last in a :class:`~code_torchrl.envs.workspace.Workspace`. One
  table ``objects`` [V+n, 4, B] holds position and per-step displacement of the UAVs,
  the obstacles and each UAV's current target. One ``index_select`` gathers, column-
  major, every UAV's other objects plus its own target; one subtraction gives every
  relative position and relative displacement, and ten in-place operations on that
  ``[V, n, ·, B]`` block give all swept UAV–UAV, UAV–obstacle and UAV–target
  distances at once (squared: only comparisons and a per-episode minimum need them).
- Every intermediate lives in the preallocated workspace, and the operations write into
  it with ``out=`` or in place (pair-sized temporaries share regions, so the working set
  stays near the L2 cache). Tensors handed out are always fresh (never written again),
  so rollouts and replay buffers that keep references see stable values.
- The B-first outputs (observation, visibility, state, rewards) are produced by one
  transposing copy each from the workspace.
"""
from __future__ import annotations

import torch

from .rules import REWARD_MODES, TaskRules
from .workspace import Workspace


class BatchedKernel:
    """Steps and observes the environments held in ``ws`` by the rules ``rules``."""

    def __init__(self, rules: TaskRules, ws: Workspace, device: torch.device) -> None:
        self.rules, self.ws, self.device = rules, ws, device
        self.use_fov = rules.fov_deg < 360
        self.no_pair = rules.no_pair
        self.timeout_terminates = rules.timeout == "terminate"
        self.exit_terminates = rules.leave_arena == "terminate"
        self.n_uavs, self.n_obstacles = ws.uav_xy.shape[0], ws.obstacle_xy.shape[0]

    def prepare_observation(self) -> None:
        """Displacements of the UAVs and every column relative to each ego, at the current positions."""
        self.prepare_headings()
        self.prepare_pairs()

    def prepare_headings(self) -> None:
        """``heading_unit`` and the UAVs' displacements over a step at the current headings."""
        ws = self.ws
        ws.unit_heading()
        torch.mul(ws.heading_unit, ws.step_length, out=ws.uav_disp)

    def prepare_pairs(self) -> None:
        """Region ``pairs``: every column's position and displacement relative to each ego UAV."""
        ws = self.ws
        torch.index_select(ws.objects, 0, ws.pair_rows, out=ws.pairs_rows)
        ws.pairs.sub_(ws.uav_rows)

    def observe(self, steps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Observation [B, n, V, 4, 2], visibility [B, n, V] and state [B, S] from the workspace.

        Needs region ``pairs`` (each column's position relative to each ego UAV, and its
        displacement relative to the ego's), ``objects``, ``heading_unit`` and the arrival
        tables of the current state; overwrites regions ``products`` and ``masks``.
        """
        ws, c = self.ws, self.ws.const
        B, n, V = ws.batch, self.n_uavs, ws.n_objects
        # which other objects each UAV senses: within range, within the aperture, present
        torch.mul(ws.rel_pos_others, ws.rel_pos_others, out=ws.sq_others)
        torch.add(ws.sq_others_x, ws.sq_others_y, out=ws.dist2_now)
        torch.le(ws.dist2_now, c["range2"], out=ws.visible_others)
        if self.use_fov:  # bearing within the aperture: rel·h >= cos(fov/2) |rel|
            torch.mul(ws.rel_pos_others, ws.heading_unit_ego, out=ws.sq_others)
            torch.add(ws.sq_others_x, ws.sq_others_y, out=ws.bearing_dot)
            torch.sqrt(ws.dist2_now, out=ws.fov_bound).mul_(c["cos_half_fov"])
            torch.ge(ws.bearing_dot, ws.fov_bound, out=ws.in_fov)
            ws.visible_others.mul_(ws.in_fov)
        torch.index_select(ws.present, 0, ws.other_rows, out=ws.present_others_rows)
        ws.visible_others.mul_(ws.present_others)
        # state and features: position, velocity, target, original velocity (unseen rows stay zero)
        torch.mul(ws.uav_xy, ws.inv_arena, out=ws.state_uav_pos)
        torch.mul(ws.target_xy, ws.inv_arena, out=ws.state_target)
        torch.mul(ws.obstacle_xy, ws.inv_arena, out=ws.state_obstacle_pos)
        torch.mul(ws.heading_unit, ws.active_3d, out=ws.state_uav_vel)
        if ws.state_time is not None:
            torch.mul(steps, -1.0 / self.rules.max_steps, out=ws.state_time).add_(c["one"])
        ws.obs_ego_pos.copy_(ws.state_uav_pos)
        ws.obs_ego_vel.copy_(ws.state_uav_vel)
        torch.sub(ws.state_target, ws.state_uav_pos, out=ws.obs_ego_target)
        ws.obs_ego_path.copy_(ws.path_dir)
        torch.mul(ws.visible_others, c["inv_range"], out=ws.pos_weight)
        torch.mul(ws.rel_pos_others, ws.pos_weight_b, out=ws.obs_others_pos)
        torch.mul(ws.visible_others, c["inv_speed_dt"], out=ws.vel_weight)
        torch.add(ws.rel_disp_others, ws.uav_disp_ego, out=ws.sq_others)  # the other objects' displacements
        torch.mul(ws.sq_others, ws.vel_weight_b, out=ws.obs_others_vel)
        # (clone, not .contiguous(): at B = 1 the transposed views are already contiguous, and an
        # output must never alias the workspace)
        obs = ws.observation_t.clone(memory_format=torch.contiguous_format).view(B, n, V, 4, 2)
        visible = torch.empty(B, n, V, dtype=torch.bool, device=self.device)
        torch.gt(ws.visible_t, c["half"], out=visible.view(B, n * V))
        return obs, visible, ws.state_t.clone(memory_format=torch.contiguous_format)

    def _team_reward(self) -> None:
        """``team_reward`` ← the reward mode over ``reward_i`` (the paper's two modes in place, others by the rules)."""
        ws, mode = self.ws, self.rules.reward
        if mode == "ave":
            torch.sum(ws.reward_i, 0, out=ws.team_reward).mul_(ws.const["inv_n"])
        elif mode == "min":
            torch.amin(ws.reward_i, 0, out=ws.team_reward)
        else:
            ws.team_reward.copy_(REWARD_MODES[mode](ws.reward_i.t()))

    def step(self, action: torch.Tensor, metric: dict[str, torch.Tensor]) -> tuple[dict, dict[str, torch.Tensor]]:
        """Advance every environment by one step with ``action`` [B, n]; return the outputs and the new metrics."""
        rules, ws, c = self.rules, self.ws, self.ws.const
        n, m = self.n_uavs, self.n_obstacles
        torch.clamp(action, -1.0, 1.0, out=ws.action_t)  # documented clamp: policies may overshoot

        # turn, then the displacement over this step
        torch.mul(ws.action, ws.turn_scale, out=ws.turn)
        ws.heading_plus_pi_nb.add_(ws.turn)
        torch.remainder(ws.heading_plus_pi, c["two_pi"], out=ws.heading_plus_pi)
        ws.unit_heading()
        torch.mul(ws.heading_unit, ws.step_length, out=ws.uav_disp)

        # swept distances of every UAV to every other object and to its own target, in one pass
        torch.index_select(ws.objects, 0, ws.pair_rows, out=ws.pairs_rows)
        ws.pairs.sub_(ws.uav_rows)  # (rel position, rel displacement) [V, n, 4, B]
        torch.mul(ws.pairs_xy, ws.rel_disp_b, out=ws.products)
        ws.products_x.add_(ws.products_y)  # (rel·rm, rm·rm)
        ws.disp_sq.clamp_min_(1e-12)
        ws.tau.div_(ws.disp_sq).clamp_(-1.0, 0.0)  # −τ* of the closest approach
        torch.addcmul(ws.rel_pos, ws.rel_disp, ws.tau_b, value=-1.0, out=ws.closest)
        ws.closest.square_()
        ws.closest_x.add_(ws.closest_y)  # squared swept distances [V, n, B]

        # collisions (pairs with an arrived UAV carry +inf)
        torch.index_select(ws.pair_penalty, 0, ws.other_rows, out=ws.penalty_others_rows)
        torch.add(ws.penalty_others, ws.pair_penalty_ego, out=ws.penalty_pairs)
        torch.add(ws.dist2_others, ws.penalty_pairs, out=ws.dist2_checked)
        if n > 1:
            torch.amin(ws.dist2_checked_uu, 0, out=ws.min_dist2_uu)
        if m > 0:
            torch.amin(ws.dist2_checked_uo, 0, out=ws.min_dist2_uo)
        torch.lt(ws.min_dist2, ws.safety2, out=ws.hits)
        torch.amax(ws.hits, 0, out=ws.hit)

        # r_i: alignment of the flown direction with the target direction (or the path)
        if rules.reward_direction == "target":
            torch.mul(ws.to_target, ws.heading_unit, out=ws.vec2)
            torch.add(ws.vec2_x, ws.vec2_y, out=ws.target_dot)
            torch.mul(ws.to_target, ws.to_target, out=ws.vec2)
            torch.add(ws.vec2_x, ws.vec2_y, out=ws.target_norm).sqrt_().clamp_min_(1e-6)
            torch.div(ws.target_dot, ws.target_norm, out=ws.reward_i)
        else:
            torch.mul(ws.heading_unit, ws.path_dir, out=ws.vec2)
            torch.add(ws.vec2_x, ws.vec2_y, out=ws.reward_i)
        torch.addcmul(ws.arrived, ws.reward_i, ws.active, out=ws.reward_i)  # arrived UAVs score 1
        torch.abs(ws.turn, out=ws.abs_turn)  # (arrived UAVs do not turn)
        if rules.r_energy:
            ws.reward_i.sub_(ws.abs_turn, alpha=rules.r_energy)
        self._team_reward()

        # metrics that use this step's motion (before the arrival tables change)
        path_length = metric["path_length"] + ws.step_length_t
        energy = metric["energy"] + ws.abs_turn_t

        # waypoints: an intermediate one counts when passed, the final target within the radius
        ws.rel_pos.add_(ws.rel_disp)  # relative positions after the move
        torch.le(ws.dist2_target, c["target_r2"], out=ws.near_target)
        torch.mul(ws.to_target, ws.path_dir, out=ws.vec2)
        torch.add(ws.vec2_x, ws.vec2_y, out=ws.past_dot)
        torch.le(ws.past_dot, c["zero"], out=ws.passed)
        torch.mul(ws.passed, ws.wp_not_last, out=ws.reached)
        torch.maximum(ws.reached, ws.near_target, out=ws.reached).mul_(ws.active)
        ws.objects_xy.add_(ws.objects_disp)  # move
        if float(ws.reached.sum()) > 0:
            torch.mul(ws.reached, ws.wp_not_last, out=ws.advanced)
            ws.reached.sub_(ws.advanced)  # reached the final target
            ws.arrived.add_(ws.reached)
            ws.wp_index.add_(ws.advanced.long())
            ws.refresh_arrival()
        steps = torch.add(metric["steps"], ws.one_long)

        # success, the other terms of the team reward, the end of the episode
        torch.amin(ws.arrived, 0, out=ws.all_arrived)
        torch.gt(ws.all_arrived, ws.hit, out=ws.success)  # all arrived and no collision
        ws.team_reward.add_(ws.hit, alpha=rules.r_collide).add_(ws.success, alpha=rules.r_target)
        if rules.absorbing_success:
            ws.team_reward.addcmul_(ws.success, torch.sub(ws.max_steps, steps))
        torch.lt(ws.uav_xy, c["zero"], out=ws.below_arena)
        torch.gt(ws.uav_xy, ws.arena, out=ws.above_arena)
        ws.below_arena.add_(ws.above_arena).mul_(ws.active_3d)
        torch.amax(ws.below_arena_rows, 0, out=ws.left_arena)
        if rules.r_exit:
            ws.team_reward.add_(ws.left_arena, alpha=rules.r_exit)
        torch.ge(steps, ws.max_steps, out=ws.ended)  # timed out, then: or left the arena
        torch.maximum(ws.hit, ws.success, out=ws.terminated)
        if self.timeout_terminates:
            torch.maximum(ws.terminated, ws.ended, out=ws.terminated)
        torch.maximum(ws.ended, ws.left_arena, out=ws.ended)
        if self.exit_terminates:
            torch.maximum(ws.terminated, ws.left_arena, out=ws.terminated)
        terminated = torch.gt(ws.terminated_1, c["half"])
        truncated = torch.gt(ws.ended_1, ws.terminated_1)
        done = torch.logical_or(terminated, truncated)

        torch.sqrt(ws.min_dist2, out=ws.min_dist).nan_to_num_(posinf=self.no_pair)
        new_metric = {
            "min_dist_u2o": torch.minimum(metric["min_dist_u2o"], ws.min_dist_uo),
            "min_dist_u2u": torch.minimum(metric["min_dist_u2u"], ws.min_dist_uu),
            "collision": torch.logical_or(metric["collision"], torch.gt(ws.hit, c["half"])),
            "success": torch.logical_or(metric["success"], torch.gt(ws.success, c["half"])),
            "path_length": path_length, "energy": energy, "episode_reward": metric["episode_reward"] + ws.team_reward,
            "steps": steps,
        }
        obs, visible, state = self.observe(steps)
        outputs = {
            "observation": obs, "visible": visible, "state": state, "done": done, "terminated": terminated,
            "truncated": truncated,
            "individual_reward": ws.reward_i_t.clone(memory_format=torch.contiguous_format),
            "reward": ws.team_reward_t.clone(memory_format=torch.contiguous_format),
        }
        return outputs, new_metric
