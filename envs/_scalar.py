"""The step of a single environment (``batch_size=1`` on the CPU) in plain Python floats.

At B = 1 a tensor operation costs a microsecond or two whatever its size, and the
vectorised step needs about a hundred of them; the same physics written out for one
environment (a few hundred float operations for a small swarm) is several times faster.
It reads the batch-last workspace of :class:`~code_torchrl.envs.swarm.SwarmAvoidanceEnv`,
writes the new state back into it and returns the outputs packed in two flat tensors,
so everything else (properties, reset, rendering, the regression tests) sees one state.
The formulas mirror ``SwarmAvoidanceEnv._step`` line by line (float64 arithmetic on
float32 state: results agree to float32 rounding).
"""
from __future__ import annotations

import array
import math

import torch

_TWO_PI = 2 * math.pi


def f32(values: list[float]) -> torch.Tensor:
    """A float32 tensor from a list (``torch.tensor(list)`` is ~6× slower for a few hundred numbers)."""
    return torch.frombuffer(array.array("f", values), dtype=torch.float32)


def i64(values: list[int]) -> torch.Tensor:
    return torch.frombuffer(array.array("q", values), dtype=torch.int64)


def bools(values: list[bool]) -> torch.Tensor:
    return torch.frombuffer(bytearray(values), dtype=torch.bool)


def scalar_step(env, action: list[float], steps: int) -> dict:
    """Advance ``env`` (B = 1) by one step with the clamped per-UAV ``action``; return the outputs.

    ``steps`` counts the steps of the episode including this one.
    """
    ws = env._ws
    n, m, W = env.n_uavs, env.n_obstacles, env.n_waypoints
    V = n + m
    PD = ws.PD.view(-1).tolist()  # [(V + n) * 4]: x, y, dx, dy per row
    HS = ws.HS.view(-1).tolist()
    ARR = ws.ARRF.view(-1).tolist()
    WPI = ws.WPI.view(-1).tolist()
    CUR = ws.CUR.view(-1).tolist()  # n * (x, y, ux, uy)
    max_turn, sdt_full, dt = env.max_turn, env._speed_dt, env.dt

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
    for i in range(n):
        PD[4 * i + 2] = hu[i][0] * sdt[i]
        PD[4 * i + 3] = hu[i][1] * sdt[i]

    # swept squared distances: every UAV against every other object and its own target
    min_uu = min_uo = math.inf
    rel_new = [[None] * V for _ in range(n)]  # rel positions after the move (col V-1 = target)
    d2_target = [0.0] * n
    ref = [None] * n
    cols_of = env._scalar_cols  # per UAV: the other objects, then its own target row
    for i in range(n):
        xi, yi, dxi, dyi = PD[4 * i: 4 * i + 4]
        for c, j in enumerate(cols_of[i]):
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
    hit = min_uu < env.d_v2v ** 2 or min_uo < env.d_obs ** 2

    # rewards
    r = []
    to_target = env.reward_direction == "target"
    for i in range(n):
        hx, hy = hu[i]
        if to_target:
            rx, ry = ref[i]
            ri = (rx * hx + ry * hy) / max(math.sqrt(rx * rx + ry * ry), 1e-6)
        else:
            ri = hx * CUR[4 * i + 2] + hy * CUR[4 * i + 3]
        r.append((1.0 if ARR[i] > 0 else ri) - env.r_energy * abs(turn[i]))
    team = sum(r) / n if env.reward_mode == "ave" else min(r)

    # waypoints, arrival, the move
    tr2 = env.target_radius ** 2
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
        wp = ws.WP[..., 0].tolist()  # [n][W][4]
        for i in range(n):
            CUR[4 * i: 4 * i + 4] = wp[i][WPI[i]]
            PD[4 * (V + i)], PD[4 * (V + i) + 1] = CUR[4 * i], CUR[4 * i + 1]

    success = all(x > 0 for x in ARR) and not hit
    team += env.r_collide * hit + env.r_target * success
    if env.absorbing_success and success:
        team += env.max_steps - steps
    W_, L_ = env.arena
    outside = any(ARR[i] == 0 and not (0 <= PD[4 * i] <= W_ and 0 <= PD[4 * i + 1] <= L_) for i in range(n))
    team += env.r_exit * outside

    # write the state back (the workspace stays the single source of truth)
    ws.PD.view(-1).copy_(f32(PD))
    ws.HS.view(-1).copy_(f32(HS))
    if advanced:
        ws.ARRF.view(-1).copy_(f32(ARR))
        ws.WPI.view(-1).copy_(i64(WPI))
        env._refresh_arrival_tables()

    # observation and state at the new positions
    inv_w, inv_l = 1.0 / W_, 1.0 / L_
    inv_r, inv_sdt = 1.0 / env.sensing_range, 1.0 / sdt_full
    r2, cosh, use_fov = env.sensing_range ** 2, env._cos_half_fov, env._use_fov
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
        for c, j in enumerate(cols_of[i][:-1]):
            rx, ry = rel_new[i][c]
            d2 = rx * rx + ry * ry
            seen = d2 <= r2 and present[j] and (not use_fov or rx * hx + ry * hy >= cosh * math.sqrt(d2))
            vis.append(seen)
            if seen:
                obs += [rx * inv_r, ry * inv_r, PD[4 * j + 2] * inv_sdt, PD[4 * j + 3] * inv_sdt, 0.0, 0.0, 0.0, 0.0]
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
    state += ws.ST_vel_o.view(-1).tolist()
    if env.observe_time:
        state.append(1.0 - steps / env.max_steps)
    return {
        "obs": obs, "vis": vis, "state": state, "r": r, "team": team, "hit": hit, "success": success,
        "outside": outside, "min_uu": min_uu, "min_uo": min_uo, "sdt": sdt, "turn": [abs(t) for t in turn],
    }
