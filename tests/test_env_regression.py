"""The fast environment step against a slow, plainly written reference.

``SwarmAvoidanceEnv`` stores its state batch-last in a preallocated workspace and
computes every swept distance in one gather (see ``envs/swarm.py``). The reference
below is the straightforward batch-first version of the same physics, written for
reading, not for speed. Both start from the same initial conditions (copied from the
environment after a seeded reset) and get the same actions; every output must agree
to float32 rounding for a few dozen steps, with UAVs turning, passing waypoints,
arriving, colliding and leaving the sensor's view.
"""
from __future__ import annotations

import math

import pytest
import torch

from code_torchrl.envs import SwarmAvoidanceEnv

ATOL = 1e-5  # normalised observations, rewards
ATOL_M = 1e-3  # metres (positions up to 300 m in float32)


def _wrap(a):
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _swept(p_a, v_a, p_b, v_b, dt):
    rel = p_a - p_b
    rm = (v_a - v_b) * dt
    denom = (rm * rm).sum(-1)
    tau = (-(rel * rm).sum(-1) / denom.clamp_min(1e-12)).clamp(0.0, 1.0)
    return (rel + rm * tau.unsqueeze(-1)).norm(dim=-1)


class Reference:
    """Batch-first reference physics, initialised from an environment right after reset."""

    def __init__(self, env: SwarmAvoidanceEnv) -> None:
        self.e = env
        self.n, self.m, self.W = env.n_uavs, env.n_obstacles, env.n_waypoints
        self.pos = env.uav_pos.clone()
        self.heading = env.uav_heading.clone()
        self.start = env.start_pos.clone()
        self.wps = env.waypoints.clone()
        self.opos = env.obs_pos.clone()
        self.ovel = env.obs_vel.clone()
        B = self.pos.shape[0]
        self.wp = torch.zeros(B, self.n, dtype=torch.long)
        self.arrived = torch.zeros(B, self.n, dtype=torch.bool)
        self.steps = torch.zeros(B, dtype=torch.long)
        self.coll = torch.zeros(B, dtype=torch.bool)
        self.exited = torch.zeros(B, dtype=torch.bool)
        self.succ = torch.zeros(B, dtype=torch.bool)
        self.path = torch.zeros(B, self.n)
        self.energy = torch.zeros(B, self.n)
        self.ep_rew = torch.zeros(B)
        d_uo, d_uu = self.pairs(torch.zeros_like(self.pos), torch.ones(B, self.n, dtype=torch.bool), sweep=False)
        self.min_uo, self.min_uu = self.smin(d_uo), self.smin(d_uu)

    def target(self):
        return self.wps.gather(2, self.wp[..., None, None].expand(*self.wp.shape, 1, 2)).squeeze(2)

    def path_dir(self):
        nodes = torch.cat([self.start.unsqueeze(2), self.wps], 2)
        prev = nodes.gather(2, self.wp[..., None, None].expand(*self.wp.shape, 1, 2)).squeeze(2)
        seg = self.target() - prev
        return seg / seg.norm(dim=-1, keepdim=True).clamp_min(1e-6)

    def pairs(self, vel, active, sweep=True):
        dt = self.e.dt if sweep else 0.0
        ovel = self.ovel if sweep else torch.zeros_like(self.ovel)
        d_uo = _swept(self.pos[:, :, None], vel[:, :, None], self.opos[:, None], ovel[:, None], dt)
        d_uo = torch.where(active[:, :, None], d_uo, torch.inf)
        d_uu = _swept(self.pos[:, :, None], vel[:, :, None], self.pos[:, None], vel[:, None], dt)
        ok = active[:, :, None] & active[:, None, :] & ~torch.eye(self.n, dtype=torch.bool)
        return d_uo, torch.where(ok, d_uu, torch.inf)

    def smin(self, d):
        if d.shape[-1] == 0 or d.numel() == 0:
            return torch.full((self.pos.shape[0],), self.e._no_pair)
        f = d.flatten(1).amin(1)
        return torch.where(torch.isfinite(f), f, torch.full_like(f, self.e._no_pair))

    def observe(self):
        e, n, m = self.e, self.n, self.m
        B, V = self.pos.shape[0], n + m
        scale = torch.tensor(e.arena)
        hu = torch.stack([self.heading.cos(), self.heading.sin()], -1)
        vel = hu * e.uav_speed * (~self.arrived).unsqueeze(-1)
        obs = torch.zeros(B, n, V, 4, 2)
        vis = torch.zeros(B, n, V, dtype=torch.bool)
        objs_p = torch.cat([self.pos, self.opos], 1)
        objs_v = torch.cat([vel, self.ovel], 1)
        present = torch.cat([~self.arrived, torch.ones(B, m, dtype=torch.bool)], 1)
        cos_half = math.cos(math.radians(e.fov_deg / 2)) if e.fov_deg < 360 else -2.0
        for i in range(n):
            others = [i] + [j for j in range(V) if j != i]
            for r, j in enumerate(others):
                rel = objs_p[:, j] - self.pos[:, i]
                dist = rel.norm(dim=-1)
                cosb = (rel * hu[:, i]).sum(-1) / dist.clamp_min(1e-6)
                seen = (dist <= e.sensing_range) & (cosb >= cos_half) & present[:, j]
                if r == 0:
                    seen = torch.ones_like(seen)
                    obs[:, i, 0, 0] = self.pos[:, i] / scale
                    obs[:, i, 0, 2] = (self.target()[:, i] - self.pos[:, i]) / scale
                    obs[:, i, 0, 3] = self.path_dir()[:, i]
                else:
                    obs[:, i, r, 0] = rel / e.sensing_range
                obs[:, i, r, 1] = objs_v[:, j] / e.uav_speed
                obs[:, i, r] *= seen[:, None, None]
                vis[:, i, r] = seen
        state = torch.cat([(self.pos / scale).flatten(1), (vel / e.uav_speed).flatten(1),
                           (self.target() / scale).flatten(1), (self.opos / scale).flatten(1),
                           (self.ovel / e.uav_speed).flatten(1)], 1)
        if e.observe_time:
            state = torch.cat([state, (1 - self.steps / e.max_steps).unsqueeze(1)], 1)
        return obs, vis, state

    def step(self, action):
        e = self.e
        a = action.reshape(self.pos.shape[0], self.n).clamp(-1, 1)
        active = ~self.arrived
        tgt, pdir = self.target(), self.path_dir()
        turn = a * e.max_turn * active
        self.heading = _wrap(self.heading + turn)
        hu = torch.stack([self.heading.cos(), self.heading.sin()], -1)
        vel = hu * e.uav_speed * active.unsqueeze(-1)
        d_uo, d_uu = self.pairs(vel, active)
        hit = (d_uo < e.d_obs).flatten(1).any(1) | (d_uu < e.d_v2v).flatten(1).any(1)
        if e.reward_direction == "target":
            ref = tgt - self.pos
            ref = ref / ref.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        else:
            ref = pdir
        r = torch.where(active, (hu * ref).sum(-1), torch.ones_like(self.heading)) - e.r_energy * turn.abs()
        new = self.pos + vel * e.dt
        last = self.wp >= self.W - 1
        d_t = _swept(self.pos, vel, tgt, torch.zeros_like(tgt), e.dt)
        passed = ((new - tgt) * pdir).sum(-1) >= 0
        reached = active & torch.where(last, d_t <= e.target_radius, passed | (d_t <= e.target_radius))
        self.pos = new
        self.opos = self.opos + self.ovel * e.dt
        self.arrived = self.arrived | (reached & last)
        self.wp = self.wp + (reached & ~last).long()
        self.steps = self.steps + 1
        success = self.arrived.all(1) & ~hit
        core = r.mean(1) if e.reward_mode == "ave" else r.amin(1)
        out_of = ((self.pos < 0) | (self.pos > torch.tensor(e.arena))).any(-1) & ~self.arrived
        team = core + e.r_collide * hit + e.r_target * success + e.r_exit * out_of.any(1)
        if e.absorbing_success:  # the arrived swarm's 1 per step, up to the horizon
            team = team + success * (e.max_steps - self.steps)
        timed_out = self.steps >= e.max_steps
        term = hit | success
        if e.leave_arena == "terminate":
            term = term | out_of.any(1)
        if e.timeout == "terminate":
            term = term | timed_out
        trunc = ~term & (timed_out | out_of.any(1))
        self.min_uo = torch.minimum(self.min_uo, self.smin(d_uo))
        self.min_uu = torch.minimum(self.min_uu, self.smin(d_uu))
        self.coll, self.succ = self.coll | hit, self.succ | success
        self.exited = self.exited | out_of.any(1)
        self.path = self.path + e.uav_speed * e.dt * active
        self.energy = self.energy + turn.abs()
        self.ep_rew = self.ep_rew + team
        obs, vis, state = self.observe()
        return dict(obs=obs, vis=vis, state=state, ri=r, team=team, term=term, trunc=trunc)


CASES = [
    # n, m, env kwargs, policy, batch, steps
    (3, 2, {}, "random", 48, 30),
    (3, 2, {}, "follow", 48, 30),
    (2, 1, {"reward": "min", "reward_direction": "original"}, "mixed", 48, 30),
    (2, 0, {}, "follow", 16, 30),  # everybody arrives: hovering, out of the checks
    (1, 1, {"fov_deg": 360.0}, "random", 32, 25),
    (5, 3, {"fov_deg": 120.0, "sensing_range": 60.0}, "random", 32, 25),
    (2, 1, {"r_exit": -7.0, "arena_width": 120.0}, "random", 48, 30),  # UAVs fly out: the exit penalty
    # the objective's options: the horizon as termination, absorbing success, energy, time in the state
    (2, 0, {"timeout": "terminate", "absorbing_success": True, "r_energy": 0.5, "observe_time": True,
            "max_steps": 20}, "mixed", 32, 30),
    (3, 2, {"timeout": "terminate", "leave_arena": "terminate", "absorbing_success": True, "r_energy": 1.0,
            "observe_time": True, "reward": "min"}, "follow", 48, 30),
    # B = 1 runs the plain-Python step (envs/_scalar.py): the same physics
    (3, 2, {}, "random", 1, 30),
    (3, 2, {}, "follow", 1, 30),
    (2, 1, {"reward": "min", "reward_direction": "original"}, "mixed", 1, 30),
    (2, 0, {}, "follow", 1, 30),
    (5, 3, {"fov_deg": 120.0, "sensing_range": 60.0}, "random", 1, 25),
    (2, 1, {"r_exit": -7.0, "arena_width": 120.0}, "random", 1, 30),
    (2, 0, {"timeout": "terminate", "absorbing_success": True, "r_energy": 0.5, "observe_time": True,
            "max_steps": 20}, "mixed", 1, 30),
    (3, 2, {"timeout": "terminate", "leave_arena": "terminate", "absorbing_success": True, "r_energy": 1.0,
            "observe_time": True, "reward": "min"}, "follow", 1, 30),
]


@pytest.mark.parametrize("n,m,kwargs,policy,B,T", CASES)
def test_matches_reference(n, m, kwargs, policy, B, T):
    env = SwarmAvoidanceEnv(n, m, batch_size=B, seed=11, **kwargs)
    td = env.reset()
    ref = Reference(env)
    obs, vis, state = ref.observe()
    torch.testing.assert_close(td["agents", "observation"], obs, atol=ATOL, rtol=0)
    assert torch.equal(td["agents", "visible"], vis)
    torch.testing.assert_close(td["state"], state, atol=ATOL, rtol=0)
    torch.testing.assert_close(td["metrics", "min_dist_u2o"], ref.min_uo, atol=ATOL_M, rtol=0)
    torch.testing.assert_close(td["metrics", "min_dist_u2u"], ref.min_uu, atol=ATOL_M, rtol=0)
    g = torch.Generator().manual_seed(5)
    for t in range(T):
        if policy == "follow" or (policy == "mixed" and t % 2 == 0):
            a = env.path_following_action()
        else:
            a = torch.rand(B, n, 1, generator=g) * 2.4 - 1.2  # some outside [-1, 1]: clamped
        td["agents", "action"] = a
        nxt = env.step(td)["next"]
        want = ref.step(a)
        torch.testing.assert_close(nxt["agents", "observation"], want["obs"], atol=ATOL, rtol=0)
        assert torch.equal(nxt["agents", "visible"], want["vis"])
        torch.testing.assert_close(nxt["state"], want["state"], atol=ATOL, rtol=0)
        torch.testing.assert_close(nxt["agents", "individual_reward"].squeeze(-1), want["ri"], atol=ATOL, rtol=0)
        torch.testing.assert_close(nxt["agents", "reward"], want["team"][:, None, None].expand(B, n, 1),
                                   atol=ATOL, rtol=0)
        assert torch.equal(nxt["terminated"].squeeze(-1), want["term"])
        assert torch.equal(nxt["truncated"].squeeze(-1), want["trunc"])
        assert torch.equal(nxt["done"].squeeze(-1), want["term"] | want["trunc"])
        met = nxt["metrics"]
        assert torch.equal(met["collision"], ref.coll) and torch.equal(met["success"], ref.succ)
        assert torch.equal(met["steps"], ref.steps)
        torch.testing.assert_close(met["min_dist_u2o"], ref.min_uo, atol=ATOL_M, rtol=0)
        torch.testing.assert_close(met["min_dist_u2u"], ref.min_uu, atol=ATOL_M, rtol=0)
        torch.testing.assert_close(met["path_length"], ref.path, atol=ATOL_M, rtol=0)
        torch.testing.assert_close(met["energy"], ref.energy, atol=ATOL, rtol=0)
        torch.testing.assert_close(met["episode_reward"], ref.ep_rew, atol=1e-4, rtol=0)
        torch.testing.assert_close(env.uav_pos, ref.pos, atol=ATOL_M, rtol=0)
        assert torch.equal(env.arrived, ref.arrived) and torch.equal(env.wp_index, ref.wp)
        td = env.step_mdp(td)
    if policy == "follow" and m == 0:
        assert bool(ref.arrived.all())  # the case exercised arrivals
    if policy == "random" and n > 1 and B > 1:
        assert bool(ref.coll.any())  # ... and collisions
    if "r_exit" in kwargs:
        assert bool(ref.exited.any())  # ... and exits, with their penalty


@pytest.mark.parametrize("seed", range(8))
def test_plain_python_step_matches_tensor_step(seed):
    """At B = 1 the env steps in plain Python floats; the batched tensor step must agree with it."""
    fast, slow = (SwarmAvoidanceEnv(3, 2, batch_size=1, seed=seed) for _ in range(2))
    slow.use_scalar_step = False
    assert fast.use_scalar_step
    ta, tb = fast.reset(), slow.reset()
    g = torch.Generator().manual_seed(seed)
    for t in range(40):
        a = fast.path_following_action() if t % 3 else torch.rand(1, 3, 1, generator=g) * 2.4 - 1.2
        ta["agents", "action"], tb["agents", "action"] = a, a.clone()
        ta, ta_ = fast.step_and_maybe_reset(ta)
        tb, tb_ = slow.step_and_maybe_reset(tb)
        for key in ta["next"].keys(True, True):
            x, y = ta["next", key], tb["next", key]
            assert x.shape == y.shape and x.dtype == y.dtype, key
            if x.is_floating_point():
                torch.testing.assert_close(x, y, atol=ATOL_M if "metrics" in key else ATOL, rtol=0, msg=str(key))
            else:
                assert torch.equal(x, y), key
        ta, tb = ta_, tb_
