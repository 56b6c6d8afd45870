"""The step of a single environment (``batch_size=1`` on the CPU) in plain Python floats.

At B = 1 a tensor operation costs a microsecond or two whatever its size, and the
batched kernel needs about a hundred of them; the same rules (``envs/rules.py``) written
out for one environment (a few hundred float operations for a small swarm) are several
times faster. The kernel reads the batch-last workspace, writes the new state back into
it and returns the outputs packed in two flat tensors, so everything else (properties,
reset, rendering, the tests) sees one state. Float64 arithmetic on float32 state: results
agree with the batched kernel to float32 rounding.
"""
from __future__ import annotations

import array
import math

import torch

from .rules import REWARD_MODES, TaskRules
from .workspace import Workspace

_TWO_PI = 2 * math.pi


def f32(values: list[float]) -> torch.Tensor:
    """A float32 tensor from a list (``torch.tensor(list)`` is ~6× slower for a few hundred numbers)."""
    return torch.frombuffer(array.array("f", values), dtype=torch.float32)


def i64(values: list[int]) -> torch.Tensor:
    return torch.frombuffer(array.array("q", values), dtype=torch.int64)


def bools(values: list[bool]) -> torch.Tensor:
    return torch.frombuffer(bytearray(values), dtype=torch.bool)


def _output_views(shapes: list[tuple[int, ...]]) -> list[tuple[tuple[int, ...], tuple[int, ...], int]]:
    """(size, stride, offset) of each output shape laid one after another in one flat tensor."""
    specs, offset = [], 0
    for shape in shapes:
        specs.append((shape, torch.empty(shape).stride(), offset))
        offset += math.prod(shape)
    return specs


class ScalarKernel:
    """Steps the one environment held in ``ws`` by the rules ``rules``."""

    def __init__(self, rules: TaskRules, ws: Workspace, n: int, m: int, state_dim: int) -> None:
        self.rules, self.ws = rules, ws
        self.n, self.m, self.W = n, m, ws.n_waypoints
        V = n + m
        self.float_views = _output_views([(1, n, V, 4, 2), (1, state_dim), (1, n, 1), (1, n, 1), (1, n), (1, n),
                                          (1,), (1,), (1,)])
        self.flag_views = _output_views([(1, n, V), (1, 1), (1, 1), (1, 1), (1,), (1,)])
        # per UAV: the other objects, then its own target row
        self.columns = [[j for j in range(V) if j != i] + [V + i] for i in range(n)]
        self.speed_dt = rules.uav_speed * rules.dt
        self.use_fov = rules.fov_deg < 360
        self.exit_terminates = rules.leave_arena == "terminate"
        self.timeout_terminates = rules.timeout == "terminate"
        self.cached = None  # (metrics dict, its values as Python numbers) written by the last step

    def forget_metrics(self) -> None:
        """The running metrics were changed from outside: read them from their tensors next step."""
        self.cached = None

    def step(self, action: torch.Tensor, met: dict[str, torch.Tensor]) -> tuple[dict, dict[str, torch.Tensor]]:
        """One step with ``action`` (B = 1); the outputs and the new metrics, as :class:`BatchedKernel`."""
        n = self.n
        a = action.reshape(-1).tolist()
        if not all(math.isfinite(x) for x in a):
            raise ValueError("SwarmAvoidanceEnv.step: action contains NaN or inf; allowed: finite values in [-1, 1]")
        a = [1.0 if x > 1.0 else (-1.0 if x < -1.0 else x) for x in a]  # documented clamp
        cached = self.cached
        if cached is not None and cached[0] is met:  # the values this kernel wrote last step
            path0, energy0, ep0, uu0, uo0, steps0, coll0, succ0 = cached[1]
        else:
            path0, energy0 = met["path_length"].view(-1).tolist(), met["energy"].view(-1).tolist()
            ep0, uu0, uo0 = met["episode_reward"].item(), met["min_dist_u2u"].item(), met["min_dist_u2o"].item()
            steps0, coll0, succ0 = met["steps"].item(), bool(met["collision"].item()), bool(met["success"].item())
        steps = steps0 + 1
        o = self.physics(a, steps)
        path = [p + d for p, d in zip(path0, o["sdt"])]
        energy = [e + d for e, d in zip(energy0, o["turn"])]
        ep_rew = ep0 + o["team"]
        no_pair = self.rules.no_pair
        mind_uu = min(uu0, math.sqrt(o["min_uu"]) if o["min_uu"] < math.inf else no_pair)
        mind_uo = min(uo0, math.sqrt(o["min_uo"]) if o["min_uo"] < math.inf else no_pair)
        timed_out = steps >= self.rules.max_steps
        term = (o["hit"] or o["success"] or (self.exit_terminates and o["outside"])
                or (self.timeout_terminates and timed_out))
        trunc = not term and (timed_out or o["outside"])
        coll, succ = coll0 or o["hit"], succ0 or o["success"]
        flat = f32(o["obs"] + o["state"] + o["r"] + [o["team"]] * n + path + energy + [ep_rew, mind_uu, mind_uo])
        obs, state, ri, team, pl, en, er, muu, muo = (flat.as_strided(*spec) for spec in self.float_views)
        flags = bools(o["vis"] + [term, trunc, term or trunc, coll, succ])
        visible, terminated, truncated, done, collision, success = (flags.as_strided(*spec) for spec in self.flag_views)
        metric = {
            "min_dist_u2o": muo, "min_dist_u2u": muu, "collision": collision, "success": success,
            "path_length": pl, "energy": en, "episode_reward": er, "steps": i64([steps]),
        }
        # float32 round trip, so the cache holds exactly what the tensors hold
        f = flat[-(2 * n + 3):].tolist()
        self.cached = (metric, (f[:n], f[n:2 * n], f[2 * n], f[2 * n + 1], f[2 * n + 2], steps, coll, succ))
        outputs = {
            "observation": obs, "visible": visible, "state": state, "done": done, "terminated": terminated,
            "truncated": truncated, "individual_reward": ri, "reward": team,
        }
        return outputs, metric

    def physics(self, action: list[float], steps: int) -> dict:
        """Advance the environment by one step with the clamped per-UAV ``action``; the outputs as Python numbers.

        ``steps`` counts the steps of the episode including this one.
        """
        rules, ws = self.rules, self.ws
        n, m, W = self.n, self.m, self.W
        V = n + m
        PD = ws.objects.view(-1).tolist()  # [(V + n) * 4]: x, y, dx, dy per row
        HS = ws.heading_plus_pi.view(-1).tolist()
        ARR = ws.arrived.view(-1).tolist()
        WPI = ws.wp_index.view(-1).tolist()
        CUR = ws.current_wp.view(-1).tolist()  # n * (x, y, ux, uy)
        max_turn, sdt_full = rules.max_turn, self.speed_dt

        # turn, displacement over this step
        act = [1.0 - x for x in ARR]
        turn = [action[i] * (act[i] * max_turn) for i in range(n)]
        hu = []
        for i in range(n):
            hs = (HS[i] + turn[i]) % _TWO_PI
            HS[i] = hs
            h = hs - math.pi
            hu.append((math.cos(h), math.sin(h)))
        sdt = [act[i] * sdt_full for i in range(n)]
        if ws.speed_scaled:
            sdt = [d * f for d, f in zip(sdt, ws.speed_scale.view(-1).tolist())]
        for i in range(n):
            PD[4 * i + 2] = hu[i][0] * sdt[i]
            PD[4 * i + 3] = hu[i][1] * sdt[i]

        # swept squared distances: every UAV against every other object and its own target
        min_uu = min_uo = math.inf
        rel_new = [[None] * V for _ in range(n)]  # rel positions after the move (col V-1 = target)
        d2_target = [0.0] * n
        ref = [None] * n
        for i in range(n):
            xi, yi, dxi, dyi = PD[4 * i: 4 * i + 4]
            for c, j in enumerate(self.columns[i]):
                rx, ry = PD[4 * j] - xi, PD[4 * j + 1] - yi
                mx, my = PD[4 * j + 2] - dxi, PD[4 * j + 3] - dyi
                a = mx * mx + my * my
                t = (rx * mx + ry * my) / max(a, 1e-12)
                t = -1.0 if t < -1.0 else (0.0 if t > 0.0 else t)
                cx, cy = rx - mx * t, ry - my * t
                d2 = cx * cx + cy * cy
                rel_new[i][c] = (rx + mx, ry + my)
                if j >= V:  # the target column
                    d2_target[i] = d2
                    ref[i] = (rx, ry)
                elif act[i] > 0:
                    if j < n:
                        if act[j] > 0 and d2 < min_uu:
                            min_uu = d2
                    elif d2 < min_uo:
                        min_uo = d2
        hit = min_uu < rules.d_v2v ** 2 or min_uo < rules.d_obs ** 2

        # rewards
        r = []
        to_target = rules.reward_direction == "target"
        for i in range(n):
            hx, hy = hu[i]
            if to_target:
                rx, ry = ref[i]
                ri = (rx * hx + ry * hy) / max(math.sqrt(rx * rx + ry * ry), 1e-6)
            else:
                ri = hx * CUR[4 * i + 2] + hy * CUR[4 * i + 3]
            r.append((1.0 if ARR[i] > 0 else ri) - rules.r_energy * abs(turn[i]))
        if rules.reward == "ave":
            team = sum(r) / n
        elif rules.reward == "min":
            team = min(r)
        else:
            team = float(REWARD_MODES[rules.reward](torch.tensor(r, dtype=torch.float64)))

        # waypoints, arrival, the move
        tr2 = rules.target_radius ** 2
        advanced = False
        for i in range(n):
            if act[i] == 0:
                continue
            rx, ry = rel_new[i][V - 1]
            passed = rx * CUR[4 * i + 2] + ry * CUR[4 * i + 3] <= 0
            notlast = WPI[i] < W - 1
            if d2_target[i] <= tr2 or (passed and notlast):
                advanced = True
                if notlast:
                    WPI[i] += 1
                else:
                    ARR[i] = 1.0
        for row in range(V):
            PD[4 * row] += PD[4 * row + 2]
            PD[4 * row + 1] += PD[4 * row + 3]
        if advanced:
            wp = ws.waypoints[..., 0].tolist()  # [n][W][4]
            for i in range(n):
                CUR[4 * i: 4 * i + 4] = wp[i][WPI[i]]
                PD[4 * (V + i)], PD[4 * (V + i) + 1] = CUR[4 * i], CUR[4 * i + 1]

        success = all(x > 0 for x in ARR) and not hit
        team += rules.r_collide * hit + rules.r_target * success
        if rules.absorbing_success and success:
            team += rules.max_steps - steps
        W_, L_ = rules.arena
        outside = any(ARR[i] == 0 and not (0 <= PD[4 * i] <= W_ and 0 <= PD[4 * i + 1] <= L_) for i in range(n))
        team += rules.r_exit * outside

        # write the state back (the workspace stays the single source of truth)
        ws.objects.view(-1).copy_(f32(PD))
        ws.heading_plus_pi.view(-1).copy_(f32(HS))
        if advanced:
            ws.arrived.view(-1).copy_(f32(ARR))
            ws.wp_index.view(-1).copy_(i64(WPI))
            ws.refresh_arrival()

        # observation and state at the new positions
        inv_w, inv_l = 1.0 / W_, 1.0 / L_
        inv_r, inv_sdt = 1.0 / rules.sensing_range, 1.0 / sdt_full
        r2, cosh, use_fov = rules.sensing_range ** 2, rules.cos_half_fov, self.use_fov
        present = [ARR[j] == 0 for j in range(n)] + [True] * m
        act_new = [1.0 - x for x in ARR]
        obs: list[float] = []
        vis: list[bool] = []
        for i in range(n):
            xi, yi = PD[4 * i], PD[4 * i + 1]
            hx, hy = hu[i]
            px, py = xi * inv_w, yi * inv_l
            tx, ty = CUR[4 * i] * inv_w, CUR[4 * i + 1] * inv_l
            obs += [px, py, hx * act_new[i], hy * act_new[i], tx - px, ty - py, CUR[4 * i + 2], CUR[4 * i + 3]]
            vis.append(True)
            for c, j in enumerate(self.columns[i][:-1]):
                rx, ry = rel_new[i][c]
                d2 = rx * rx + ry * ry
                seen = d2 <= r2 and present[j] and (not use_fov or rx * hx + ry * hy >= cosh * math.sqrt(d2))
                vis.append(seen)
                if seen:
                    obs += [rx * inv_r, ry * inv_r, PD[4 * j + 2] * inv_sdt, PD[4 * j + 3] * inv_sdt,
                            0.0, 0.0, 0.0, 0.0]
                else:
                    obs += [0.0] * 8
        state = []
        for i in range(n):
            state += [PD[4 * i] * inv_w, PD[4 * i + 1] * inv_l]
        for i in range(n):
            state += [hu[i][0] * act_new[i], hu[i][1] * act_new[i]]
        for i in range(n):
            state += [CUR[4 * i] * inv_w, CUR[4 * i + 1] * inv_l]
        for j in range(n, V):
            state += [PD[4 * j] * inv_w, PD[4 * j + 1] * inv_l]
        state += ws.state_obstacle_vel.view(-1).tolist()
        if rules.observe_time:
            state.append(1.0 - steps / rules.max_steps)
        return {
            "obs": obs, "vis": vis, "state": state, "r": r, "team": team, "hit": hit, "success": success,
            "outside": outside, "min_uu": min_uu, "min_uo": min_uo, "sdt": sdt, "turn": [abs(t) for t in turn],
        }
