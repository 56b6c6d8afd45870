"""``SwarmAvoidanceEnv``: n UAVs avoid m dynamic obstacles on the way to their targets.

The task of the CoDe paper as a batched TorchRL environment. All physics is tensor
arithmetic over the whole batch (no Python loop over environments, UAVs or obstacles),
so one instance simulates thousands of episodes on a CPU or a GPU.

Per step, each UAV turns by ``action · max_turn`` and flies straight at constant speed
for ``dt``; obstacles fly straight at constant speed. Collisions are detected on the
swept motion of every UAV–obstacle and UAV–UAV pair. See ``docs/environment.md`` for
the observation layout, the rewards and the chosen open parameters, and
``docs/performance.md`` for the throughput.

How the step is made fast (``docs/performance.md`` has the numbers):

- The simulator state is stored *batch-last* (``[objects, channels, B]``): every
  elementwise operation then runs over one contiguous, vectorisable batch dimension,
  and broadcasting over objects never lands in the innermost dimension.
- One table ``PD`` [V+n, 4, B] holds position and per-step displacement of the UAVs,
  the obstacles and each UAV's current target. One ``index_select`` gathers, column-
  major, every UAV's other objects plus its own target; one subtraction gives every
  relative position and relative displacement, and ten in-place operations on that
  ``[V, n, ·, B]`` block give all swept UAV–UAV, UAV–obstacle and UAV–target
  distances at once (squared: only comparisons and a per-episode minimum need them).
- Every intermediate lives in a preallocated workspace with precomputed views, and
  the operations write into it with ``out=`` or in place (pair-sized temporaries share
  regions, so the working set stays near the L2 cache); masks are 0/1 floats and
  constants 0-dim tensors (see :class:`_Workspace`). Tensors handed out in a
  tensordict are always fresh (never written again), so rollouts and replay buffers
  that keep references see stable values.
- The B-first outputs (observation, visibility, state, rewards) are produced by one
  transposing copy each from the workspace, and the tensordicts are built without
  per-leaf validation (their shapes are right by construction).
- At B = 1 on the CPU the step runs in plain Python floats (``envs/_scalar.py``) on
  the same workspace state: there a tensor operation costs the same for one element as
  for a thousand.

The B-first properties ``uav_pos``, ``uav_heading``, ``obs_pos``, ``waypoints``, ...
read (and, by assignment, write) the same state.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ._scalar import bools, f32, i64, scalar_step
from .physics import wrap_angle
from .scenario import sample_scenarios

REWARD_MODES = ("ave", "min")
REWARD_DIRECTIONS = ("target", "original")
LEAVE_ARENA = ("truncate", "terminate")
TIMEOUTS = ("truncate", "terminate")
METRIC_KEYS = ("min_dist_u2o", "min_dist_u2u", "collision", "success", "path_length", "energy", "episode_reward", "steps")

_TWO_PI = 2 * math.pi


def _require(ok: bool, name: str, value, allowed: str) -> None:
    if not ok:
        raise ValueError(f"SwarmAvoidanceEnv: {name}={value!r} is invalid; allowed: {allowed}")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


class _Workspace:
    """Preallocated batch-last state and scratch tensors with their views (see module docstring).

    Pair tensors are column-major, ``[V, n, ..., B]``: column j < V−1 is UAV i's
    observation row j + 1 (the other UAVs, then the obstacles), column V−1 its own
    current target. Masks are float 0/1 tensors: on CPU, reading bool tensors in
    ``where``/``masked_fill``/bool→float conversions is an order of magnitude slower
    than float arithmetic. Constants are 0-dim tensors: an operation with a Python
    number wraps and converts it on every call, which at small batch sizes costs more
    than the operation itself.
    """

    def __init__(self, n: int, m: int, W: int, B: int, device: torch.device, *, arena: tuple[float, float],
                 consts: dict[str, float], time_row: bool = False) -> None:
        V = n + m
        K = V - 1  # other objects seen by each UAV
        S = 6 * n + 4 * m + int(time_row)
        f32 = dict(dtype=torch.float32, device=device)
        z = lambda *s: torch.zeros(*s, **f32)  # noqa: E731
        self.c = {k: torch.tensor(v, **f32) for k, v in consts.items()}
        self.ONE_L = torch.tensor(1, dtype=torch.long, device=device)
        self.MAXSTEPS = torch.tensor(int(consts["max_steps"]), dtype=torch.long, device=device)

        # ---------------------------------------------------------------- state
        self.PD = z(V + n, 4, B)  # x, y, dx, dy: UAVs, obstacles, current targets (dx = dy = 0)
        self.PD_xy, self.PD_d = self.PD[:, :2], self.PD[:, 2:]
        self.PD_u_xy, self.PD_u_d = self.PD[:n, :2], self.PD[:n, 2:]
        self.PD_u_0 = self.PD[:n].unsqueeze(0)  # [1, n, 4, B]
        self.PD_o_xy, self.PD_o_d = self.PD[n:V, :2], self.PD[n:V, 2:]
        self.PD_t_xy = self.PD[V:, :2]
        self.HS = z(n, 1, B)  # heading + π, in [0, 2π)
        self.HS_2 = self.HS.view(n, B)
        self.start = z(n, 2, B)
        self.WP = z(n, W, 4, B)  # waypoint x, y and unit direction of the segment ending there
        self.WPI = torch.zeros(n, B, dtype=torch.long, device=device)
        self.WPI_idx = self.WPI.view(n, 1, 1, B).expand(n, 1, 4, B)
        self.CUR = z(n, 1, 4, B)  # current waypoint (x, y, ux, uy)
        self.CUR_xy, self.PDIR = self.CUR[:, 0, :2], self.CUR[:, 0, 2:]
        self.NOTLAST = z(n, B)  # 1: the current waypoint is an intermediate one
        self.ARRF = z(n, B)  # 1: arrived
        self.ACTF = torch.ones(n, B, **f32)  # 1 − ARRF
        self.ACTF_1 = self.ACTF.unsqueeze(1)
        self.TS = z(n, B)  # max_turn · active
        self.SDT = z(n, 1, B)  # speed · dt · active
        self.SDT_T = self.SDT.view(n, B).t()
        self.PRESENT = torch.ones(V, B, **f32)  # sensed at all (arrived UAVs are not)
        self.PRESENT_u = self.PRESENT[:n]
        self.PEN = z(V, B)  # +inf for arrived UAVs: their pairs leave the checks
        self.PEN_u, self.PEN_u_0 = self.PEN[:n], self.PEN[:n].unsqueeze(0)
        self.OVEL = z(m, 2, B)  # obstacle velocities

        # ---------------------------------------------------------------- scratch
        # At B = 1024 the step's working set decides its speed (it has to stay within
        # the L2 cache), so the pair-sized temporaries share three regions, each reused
        # in place by consecutive phases of the step (see ``_step`` / ``_observe``).
        self.A = z(n, B)
        self.A_T = self.A.t()
        self.TURN, self.ABST = z(n, B), z(n, B)
        self.ABST_T = self.ABST.t()
        self.HU = z(n, 2, B)
        self.HU_0 = self.HU.unsqueeze(0)
        # region R [V, n, 4, B]: gathered rows, then (rel position, rel displacement);
        # the rel positions are advanced in place to the positions after the move
        self.R = z(V, n, 4, B)
        self.R_rows = self.R.view(V * n, 4, B)
        self.REL, self.RM = self.R[:, :, :2], self.R[:, :, 2:]
        self.R5 = self.R.view(V, n, 2, 2, B)
        self.RM_2 = self.RM.unsqueeze(2)
        self.REF = self.R[K, :, :2]  # target − position (before the move)
        self.RNEW_O, self.RNEW_T = self.R[:K, :, :2], self.R[K, :, :2]  # (after the move)
        self.RM_O = self.R[:K, :, 2:]
        # region P [V, n, 2, 2, B]: products → dot products → τ; then the closest-approach
        # vectors → squared swept distances; in _observe the visibility temporaries
        flat = z(max(4 * V, 5 * K) * n * B)
        self.P = flat[: 4 * V * n * B].view(V, n, 2, 2, B)
        self.PRD_x, self.PRD_y = self.P[:, :, :, 0], self.P[:, :, :, 1]
        self.P2_b, self.P2_a = self.P[:, :, 0, 0], self.P[:, :, 1, 0]  # rel·rm, rm·rm; τ into P2_b
        self.T_2 = self.P2_b.unsqueeze(2)
        self.CL = self.P[:, :, :, 1]  # closest-approach vectors (x, y)
        self.CL_x, self.CL_y = self.P[:, :, 0, 1], self.P[:, :, 1, 1]  # → squared distances into CL_x
        self.D2_O, self.D2_T = self.CL_x[:K], self.CL_x[K]
        kn = K * n * B
        self.Q = flat[: 2 * kn].view(K, n, 2, B)
        self.Q_x, self.Q_y = self.Q[:, :, 0], self.Q[:, :, 1]
        self.D2N, self.DH, self.DN = (flat[(2 + i) * kn: (3 + i) * kn].view(K, n, B) for i in range(3))
        # region X: 4 × [K, n, B]: penalties and masked distances, then visibility weights
        self.Xr = z(4, K, n, B)
        self.PPR = self.Xr[0].view(K * n, B)
        self.PPR3, self.PP, self.D2C = self.Xr[0], self.Xr[1], self.Xr[2]
        self.D2C_uu = self.D2C[: n - 1].view((n - 1) * n, B)
        self.D2C_uo = self.D2C[n - 1:].view(m * n, B)
        self.VF, self.PR3, self.WR, self.WV = self.Xr[0], self.Xr[1], self.Xr[2], self.Xr[3]
        self.PR = self.PR3.view(K * n, B)
        self.WR_2, self.WV_2 = self.WR.unsqueeze(2), self.WV.unsqueeze(2)
        self.MM = torch.full((2, B), float("inf"), **f32)
        self.MM_uu, self.MM_uo = self.MM[0], self.MM[1]
        self.SQ = z(2, B)
        self.SQ_uu, self.SQ_uo = self.SQ[0], self.SQ[1]
        self.HITS = z(2, B)
        self.HIT, self.SUCC, self.TERM, self.TT, self.OUTANY, self.ALLARR = (z(B) for _ in range(6))
        self.TERM_1, self.TT_1 = self.TERM.view(B, 1), self.TT.view(B, 1)
        self.V2 = z(n, 2, B)
        self.V2_x, self.V2_y = self.V2[:, 0], self.V2[:, 1]
        self.PD_u_d_0 = self.PD_u_d.unsqueeze(0)
        self.RH, self.RN, self.RI = z(n, B), z(n, B), z(n, B)
        self.RI_T = self.RI.t().unsqueeze(-1)  # [B, n, 1]
        self.TEAM = z(B)
        self.TEAM_X = self.TEAM.view(B, 1, 1).expand(B, n, 1)
        self.NEAR, self.PASSED, self.X, self.ADV = z(n, B), z(n, B), z(n, B), z(n, B)
        self.PS = z(n, B)
        self.O1, self.O2 = z(n, 2, B), z(n, 2, B)
        self.O1_f = self.O1.view(2 * n, B)
        self.ARENA = torch.tensor(arena, **f32).view(1, 2, 1)
        self.INV_SCALE = 1.0 / self.ARENA
        self.HOFF = torch.tensor([math.pi, 1.5 * math.pi], **f32).view(1, 2, 1)  # HS − HOFF = (h, h − π/2)
        self.THR2 = z(2, 1)

        # ---------------------------------------------------------------- observation and state
        self.VISb = z(n, V, B)  # memory in output order (n, V); the ego column stays 1
        self.VISb[:, 0] = 1.0
        self.VIS = self.VISb[:, 1:].transpose(0, 1)  # [K, n, B] view: the other objects
        self.VIS_T = self.VISb.view(n * V, B).t()
        self.OB = z(n, V, 4, 2, B)  # the never-written parts stay zero
        OBt = self.OB.transpose(0, 1)
        self.OB_pos, self.OB_vel, self.OB_tgt, self.OB_ov = (self.OB[:, 0, f] for f in range(4))
        self.OB_rel, self.OB_ovel = OBt[1:, :, 0], OBt[1:, :, 1]
        self.OB_T = self.OB.view(n * V * 8, B).t()
        self.ST = z(S, B)
        self.ST_pos_u = self.ST[: 2 * n].view(n, 2, B)
        self.ST_vel_u = self.ST[2 * n: 4 * n].view(n, 2, B)
        self.ST_tgt = self.ST[4 * n: 6 * n].view(n, 2, B)
        self.ST_pos_o = self.ST[6 * n: 6 * n + 2 * m].view(m, 2, B)
        self.ST_vel_o = self.ST[6 * n + 2 * m: 6 * n + 4 * m].view(m, 2, B)
        self.ST_time = self.ST[6 * n + 4 * m] if time_row else None  # [B] share of the horizon left
        self.ST_T = self.ST.t()


class SwarmAvoidanceEnv(EnvBase):
    """Cooperative collision avoidance for a small UAV swarm (TorchRL ``EnvBase``).

    Keys (B = ``batch_size``, n = ``n_uavs``, m = ``n_obstacles``, V = n + m):

    - ``("agents", "observation")`` [B, n, V, 4, 2]: row 0 is the ego UAV, then the
      other UAVs, then the obstacles; features position, velocity, target position,
      original velocity; layers x, y. Rows of unseen objects are zero.
    - ``("agents", "visible")`` [B, n, V] bool; ``"state"`` [B, 6n + 4m].
    - ``("agents", "action")`` [B, n, 1] in [-1, 1] (values outside are clamped, NaN
      or inf raise ``ValueError``); heading change = action · ``max_turn``.
    - ``("agents", "reward")`` [B, n, 1] team reward; ``("agents", "individual_reward")``
      [B, n, 1] each UAV's r_i.
    - ``"done"``, ``"terminated"``, ``"truncated"`` [B, 1]; ``("metrics", ...)``.

    A ``"_step"`` mask [B] in the input of :meth:`step` (TorchRL writes it in
    ``rollout(break_when_any_done=False)`` once some environments are done) freezes
    the environments it marks False: their state and running metrics stay as they
    were. Stepping a done environment without a reset otherwise continues its
    physics (TorchRL's collectors and ``rollout`` reset or freeze it first).
    """

    batch_locked = True

    def __init__(
        self,
        n_uavs: int = 2,
        n_obstacles: int = 1,
        *,
        batch_size: int | Sequence[int] = 1,
        arena_width: float = 300.0,
        arena_length: float = 300.0,
        dt: float = 1.0,
        max_steps: int = 60,
        uav_speed: float = 10.0,
        obstacle_speed: float = 5.0,
        sensing_range: float = 100.0,
        fov_deg: float = 270.0,
        d_obs: float = 10.0,
        d_v2v: float = 10.0,
        target_radius: float = 15.0,
        max_turn_deg: float = 90.0,
        reward: str = "ave",
        reward_direction: str = "target",
        leave_arena: str = "truncate",
        timeout: str = "truncate",
        absorbing_success: bool = False,
        r_energy: float = 0.0,
        observe_time: bool = False,
        r_collide: float = -10.0,
        r_target: float = 10.0,
        r_exit: float = 0.0,
        formation_spacing: float = 30.0,
        n_waypoints: int = 3,
        path_jitter: float = 20.0,
        meet_time: tuple[float, float] = (8.0, 16.0),
        approach_cone_deg: float = 60.0,
        aim_jitter: float = 4.0,
        record_trajectories: bool = False,
        device: torch.device | str | None = "cpu",
        seed: int | None = None,
    ) -> None:
        if _is_int(batch_size):
            batch_size = (batch_size,)
        _require(isinstance(batch_size, (tuple, list, torch.Size)) and len(batch_size) == 1
                 and _is_int(int(batch_size[0])) and int(batch_size[0]) >= 1,
                 "batch_size", batch_size, "a single positive integer")
        batch_size = (int(batch_size[0]),)
        _require(_is_int(n_uavs) and n_uavs >= 1, "n_uavs", n_uavs, "an integer >= 1")
        _require(_is_int(n_obstacles) and n_obstacles >= 0, "n_obstacles", n_obstacles, "an integer >= 0")
        for name, val in (("arena_width", arena_width), ("arena_length", arena_length), ("dt", dt),
                          ("uav_speed", uav_speed), ("sensing_range", sensing_range), ("d_obs", d_obs),
                          ("d_v2v", d_v2v), ("target_radius", target_radius), ("formation_spacing", formation_spacing)):
            _require(_is_number(val) and val > 0, name, val, "a finite number > 0")
        _require(_is_number(obstacle_speed) and obstacle_speed >= 0, "obstacle_speed", obstacle_speed, "a finite number >= 0")
        _require(_is_int(max_steps) and max_steps >= 1, "max_steps", max_steps, "an integer >= 1")
        _require(_is_number(fov_deg) and 0 < fov_deg <= 360, "fov_deg", fov_deg, "a number in (0, 360]")
        _require(_is_number(max_turn_deg) and 0 < max_turn_deg <= 180, "max_turn_deg", max_turn_deg, "a number in (0, 180]")
        _require(reward in REWARD_MODES, "reward", reward, " | ".join(REWARD_MODES))
        _require(reward_direction in REWARD_DIRECTIONS, "reward_direction", reward_direction, " | ".join(REWARD_DIRECTIONS))
        _require(leave_arena in LEAVE_ARENA, "leave_arena", leave_arena, " | ".join(LEAVE_ARENA))
        _require(timeout in TIMEOUTS, "timeout", timeout, " | ".join(TIMEOUTS))
        _require(isinstance(absorbing_success, bool), "absorbing_success", absorbing_success, "true | false")
        _require(_is_number(r_energy) and r_energy >= 0, "r_energy", r_energy, "a finite number >= 0")
        _require(isinstance(observe_time, bool), "observe_time", observe_time, "true | false")
        _require(_is_number(r_collide), "r_collide", r_collide, "a finite number")
        _require(_is_number(r_target), "r_target", r_target, "a finite number")
        _require(_is_number(r_exit), "r_exit", r_exit, "a finite number")
        _require(_is_int(n_waypoints) and n_waypoints >= 1, "n_waypoints", n_waypoints, "an integer >= 1")
        _require(_is_number(path_jitter) and path_jitter >= 0, "path_jitter", path_jitter, "a finite number >= 0")
        _require(_is_number(aim_jitter) and aim_jitter >= 0, "aim_jitter", aim_jitter, "a finite number >= 0")
        _require(_is_number(approach_cone_deg) and 0 <= approach_cone_deg <= 180, "approach_cone_deg",
                 approach_cone_deg, "a number in [0, 180]")
        _require(isinstance(meet_time, (tuple, list)) and len(meet_time) == 2 and all(_is_number(t) for t in meet_time)
                 and 0 < meet_time[0] <= meet_time[1], "meet_time", meet_time, "(low, high) with 0 < low <= high")
        super().__init__(device=device, batch_size=torch.Size(batch_size))
        self.n_uavs, self.n_obstacles = n_uavs, n_obstacles
        self.n_objects = n_uavs + n_obstacles
        self.arena = (float(arena_width), float(arena_length))
        self.dt, self.max_steps = float(dt), max_steps
        self.uav_speed, self.obstacle_speed = float(uav_speed), float(obstacle_speed)
        self.sensing_range, self.fov_deg = float(sensing_range), float(fov_deg)
        self.d_obs, self.d_v2v, self.target_radius = float(d_obs), float(d_v2v), float(target_radius)
        self.max_turn = math.radians(max_turn_deg)
        self.reward_mode, self.reward_direction = reward, reward_direction
        # a UAV leaving the arena ends the episode: as a truncation (the default, the
        # episode is cut) or as a termination (a failed mission: nothing to bootstrap)
        self.leave_arena = leave_arena
        self._exit_terminates = leave_arena == "terminate"
        # the horizon: "truncate" cuts the episode (TD targets bootstrap through it, as if the
        # mission went on); "terminate" makes running out of time a failed mission
        self.timeout = timeout
        self._timeout_terminates = timeout == "terminate"
        # on the success step, the reward the arrived swarm would collect (1 per step) up to
        # the horizon: finishing early is then never worth less than flying on
        self.absorbing_success = absorbing_success
        # each UAV's reward pays r_energy per radian of heading change (the energy cost E_n)
        self.r_energy = float(r_energy)
        # "state" ends with the share of the horizon left, so a critic can value the time limit
        self.observe_time = observe_time
        self.r_collide, self.r_target = float(r_collide), float(r_target)
        # added to the team reward on the step a UAV that has not arrived leaves the arena;
        # 0 (the paper) makes flying out free, which larger swarms learn to exploit
        self.r_exit = float(r_exit)
        self.scenario_kwargs = dict(
            n_uavs=n_uavs, n_obstacles=n_obstacles, arena_width=float(arena_width), arena_length=float(arena_length),
            uav_speed=float(uav_speed), obstacle_speed=float(obstacle_speed), formation_spacing=float(formation_spacing),
            n_waypoints=n_waypoints, path_jitter=float(path_jitter), meet_time=tuple(float(t) for t in meet_time),
            approach_cone_deg=float(approach_cone_deg), aim_jitter=float(aim_jitter),
        )
        self.n_waypoints = n_waypoints
        self.record_trajectories = record_trajectories
        self.state_dim = 6 * n_uavs + 4 * n_obstacles + int(observe_time)
        self._cos_half_fov = math.cos(math.radians(min(fov_deg, 359.999) / 2)) if fov_deg < 360 else -2.0
        self._use_fov = fov_deg < 360
        self._no_pair = math.hypot(*self.arena)  # reported min distance when no pair exists
        self._speed_dt = self.uav_speed * self.dt
        self._row_index = self._make_row_index().to(self.device)
        targets = torch.arange(self.n_objects, self.n_objects + n_uavs, dtype=torch.long).unsqueeze(1)
        # rows of PD gathered, column-major [V, n]: the other objects of every UAV, then its own target
        self._rows = torch.cat([self._row_index.cpu()[:, 1:], targets], dim=1).t().flatten().to(self.device)
        self._rows_o = self._row_index[:, 1:].t().flatten()
        self._agents_bs = torch.Size([batch_size[0], n_uavs])
        self._rng = torch.Generator(device=self.device)
        self._set_seed(seed)
        self._make_specs()
        self._allocate_state()
        # B = 1 on the CPU: step in plain Python floats (envs/_scalar.py), several times faster
        # than a hundred tensor operations on one element each; same physics, same state
        self.use_scalar_step = batch_size[0] == 1 and self.device.type == "cpu"
        self._scalar_views = self._make_scalar_views()
        self._scalar_cols = [[j for j in range(self.n_objects) if j != i] + [self.n_objects + i] for i in range(n_uavs)]

    # ------------------------------------------------------------------ setup
    def _make_row_index(self) -> torch.Tensor:
        """[n, V] object index per observation row: ego first, then the rest in order."""
        rows = []
        for i in range(self.n_uavs):
            rows.append([i] + [j for j in range(self.n_objects) if j != i])
        return torch.tensor(rows, dtype=torch.long)

    def _make_specs(self) -> None:
        B, n, V = self.batch_size[0], self.n_uavs, self.n_objects
        dev = self.device
        agents_obs = Composite(
            observation=Unbounded((B, n, V, 4, 2), device=dev),
            visible=Categorical(2, (B, n, V), dtype=torch.bool, device=dev),
            individual_reward=Unbounded((B, n, 1), device=dev),
            shape=(B, n), device=dev,
        )
        metrics = Composite(
            min_dist_u2o=Unbounded((B,), device=dev),
            min_dist_u2u=Unbounded((B,), device=dev),
            collision=Categorical(2, (B,), dtype=torch.bool, device=dev),
            success=Categorical(2, (B,), dtype=torch.bool, device=dev),
            path_length=Unbounded((B, n), device=dev),
            energy=Unbounded((B, n), device=dev),
            episode_reward=Unbounded((B,), device=dev),
            steps=Unbounded((B,), dtype=torch.int64, device=dev),
            shape=(B,), device=dev,
        )
        self.observation_spec = Composite(
            agents=agents_obs, state=Unbounded((B, self.state_dim), device=dev), metrics=metrics,
            shape=(B,), device=dev,
        )
        self.action_spec = Composite(
            agents=Composite(action=Bounded(-1.0, 1.0, (B, n, 1), device=dev), shape=(B, n), device=dev),
            shape=(B,), device=dev,
        )
        self._action_shape = torch.Size((B, n, 1))  # checked on every step: one Size comparison
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((B, n, 1), device=dev), shape=(B, n), device=dev),
            shape=(B,), device=dev,
        )
        self.done_spec = Composite(
            done=Categorical(2, (B, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, (B, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, (B, 1), dtype=torch.bool, device=dev),
            shape=(B,), device=dev,
        )

    def _allocate_state(self) -> None:
        B, n = self.batch_size[0], self.n_uavs
        dev = self.device
        consts = dict(
            max_turn=self.max_turn, speed_dt=self._speed_dt, inv_speed_dt=1.0 / self._speed_dt,
            inv_range=1.0 / self.sensing_range, range2=self.sensing_range ** 2, cos_half_fov=self._cos_half_fov,
            target_r2=self.target_radius ** 2, r_collide=self.r_collide, r_target=self.r_target, inv_n=1.0 / n,
            zero=0.0, one=1.0, half=0.5, two_pi=_TWO_PI, max_steps=float(self.max_steps),
        )
        self._ws = ws = _Workspace(n, self.n_obstacles, self.n_waypoints, B, dev, arena=self.arena, consts=consts,
                                   time_row=self.observe_time)
        ws.THR2.copy_(torch.tensor([[self.d_v2v ** 2], [self.d_obs ** 2]]))
        self._refresh_arrival_tables()
        # running metrics (a plain dict, so updating them costs no Module attribute
        # logic): always replaced, never written in place, so a tensordict returned
        # earlier keeps the values it was returned with
        self._metric = self._zero_metrics()
        self._py_metric = None  # the scalar step's copy of the metric values (B = 1)
        self.history: list[dict[str, torch.Tensor]] = []

    @property
    def rng(self) -> torch.Generator:
        """The generator of the scenarios. Accessing it (to save or restore its state) discards the
        scenarios drawn ahead for partial resets, so what follows depends only on its state."""
        self._pool, self._pool_next = None, 0
        return self._rng

    def _zero_metrics(self) -> dict[str, torch.Tensor]:
        B, n, dev = self.batch_size[0], self.n_uavs, self.device
        return {
            "min_dist_u2o": torch.full((B,), self._no_pair, device=dev),
            "min_dist_u2u": torch.full((B,), self._no_pair, device=dev),
            "collision": torch.zeros(B, dtype=torch.bool, device=dev),
            "success": torch.zeros(B, dtype=torch.bool, device=dev),
            "path_length": torch.zeros(B, n, device=dev), "energy": torch.zeros(B, n, device=dev),
            "episode_reward": torch.zeros(B, device=dev),
            "steps": torch.zeros(B, dtype=torch.long, device=dev),
        }

    def _set_seed(self, seed: int | None) -> int | None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self._rng.manual_seed(int(seed))
        self._pool, self._pool_next = None, 0  # scenarios drawn ahead for partial resets
        return seed

    # ------------------------------------------------------------------ B-first views of the state
    # Each property returns a view of the simulator state, B first; assigning to the
    # property (``env.uav_pos = t``) copies ``t`` in and refreshes the derived tables.
    # After an in-place write through a view, call :meth:`refresh_derived`.
    def _assign(self, view: torch.Tensor, value, dtype=torch.float32) -> None:
        view.copy_(torch.as_tensor(value, dtype=dtype, device=self.device).expand(view.shape))
        self.refresh_derived()

    @property
    def uav_pos(self) -> torch.Tensor:
        """[B, n, 2] UAV positions (m)."""
        return self._ws.PD_u_xy.permute(2, 0, 1)

    @uav_pos.setter
    def uav_pos(self, value) -> None:
        self._assign(self.uav_pos, value)

    @property
    def uav_heading(self) -> torch.Tensor:
        """[B, n] UAV headings (rad, in [-π, π)); a copy (the state stores heading + π)."""
        return (self._ws.HS_2 - math.pi).t()

    @uav_heading.setter
    def uav_heading(self, value) -> None:
        value = torch.as_tensor(value, dtype=torch.float32, device=self.device).expand(*self._agents_bs)
        self._ws.HS_2.copy_(torch.remainder(value.t() + math.pi, _TWO_PI))
        self.refresh_derived()

    @property
    def obs_pos(self) -> torch.Tensor:
        """[B, m, 2] obstacle positions (m)."""
        return self._ws.PD_o_xy.permute(2, 0, 1)

    @obs_pos.setter
    def obs_pos(self, value) -> None:
        self._assign(self.obs_pos, value)

    @property
    def obs_vel(self) -> torch.Tensor:
        """[B, m, 2] obstacle velocities (m/s)."""
        return self._ws.OVEL.permute(2, 0, 1)

    @obs_vel.setter
    def obs_vel(self, value) -> None:
        self._assign(self.obs_vel, value)

    @property
    def start_pos(self) -> torch.Tensor:
        """[B, n, 2] spawn points (start of the first path segment)."""
        return self._ws.start.permute(2, 0, 1)

    @start_pos.setter
    def start_pos(self, value) -> None:
        self._assign(self.start_pos, value)

    @property
    def waypoints(self) -> torch.Tensor:
        """[B, n, W, 2] pre-planned waypoints; the last one is the target."""
        return self._ws.WP[:, :, :2].permute(3, 0, 1, 2)

    @waypoints.setter
    def waypoints(self, value) -> None:
        self._assign(self.waypoints, value)

    @property
    def wp_index(self) -> torch.Tensor:
        """[B, n] index of each UAV's current waypoint."""
        return self._ws.WPI.t()

    @wp_index.setter
    def wp_index(self, value) -> None:
        value = torch.as_tensor(value, dtype=torch.long, device=self.device).clamp(0, self.n_waypoints - 1)
        self._assign(self.wp_index, value, dtype=torch.long)

    @property
    def arrived(self) -> torch.Tensor:
        """[B, n] bool: UAVs that reached their final target (they hover and leave the checks); a copy."""
        return self._ws.ARRF.t() > 0.5

    @arrived.setter
    def arrived(self, value) -> None:
        self._assign(self._ws.ARRF.t(), torch.as_tensor(value, dtype=torch.bool, device=self.device).float())

    @property
    def step_count(self) -> torch.Tensor:
        """[B] steps taken in the current episode."""
        return self._metric["steps"]

    @step_count.setter
    def step_count(self, value) -> None:
        value = torch.as_tensor(value, dtype=torch.long, device=self.device)
        self._metric["steps"] = value.expand(self.batch_size[0]).clone()
        self._py_metric = None

    @property
    def metric(self) -> dict[str, torch.Tensor]:
        """The running metrics of the current episodes, B first (a new dict of the current tensors)."""
        return self._metric_out()

    def refresh_derived(self) -> None:
        """Recompute every derived table (segment directions, current targets, displacements, masks)."""
        ws = self._ws
        nodes = torch.cat([ws.start.unsqueeze(1), ws.WP[:, :, :2]], dim=1)  # [n, W+1, 2, B]
        seg = nodes[:, 1:] - nodes[:, :-1]
        sq = seg * seg  # (|seg| by hand: vector_norm over a middle dim is slow on CPU)
        ws.WP[:, :, 2:] = seg / (sq[:, :, :1] + sq[:, :, 1:]).sqrt_().clamp_min_(1e-6)
        ws.PD_o_d.copy_(ws.OVEL * self.dt)
        ws.ST_vel_o.copy_(ws.OVEL / self.uav_speed)
        ws.PD[self.n_objects:, 2:] = 0.0
        self._refresh_arrival_tables()

    def _refresh_arrival_tables(self) -> None:
        """Masks and scales that change when a UAV reaches a waypoint or its target."""
        ws, c = self._ws, self._ws.c
        torch.sub(c["one"], ws.ARRF, out=ws.ACTF)
        torch.mul(ws.ACTF, c["max_turn"], out=ws.TS)
        torch.mul(ws.ACTF_1, c["speed_dt"], out=ws.SDT)
        ws.PRESENT_u.copy_(ws.ACTF)
        torch.div(ws.ARRF, ws.ACTF, out=ws.PEN_u)  # 0 / 1 = 0, 1 / 0 = +inf
        torch.lt(ws.WPI, self.n_waypoints - 1, out=ws.NOTLAST)
        torch.gather(ws.WP, 1, ws.WPI_idx, out=ws.CUR)
        ws.PD_t_xy.copy_(ws.CUR_xy)

    def _unit_heading(self) -> None:
        ws = self._ws
        torch.sub(ws.HS, ws.HOFF, out=ws.HU)
        ws.HU.cos_()

    # ------------------------------------------------------------------ helpers (B-first)
    def _current_waypoint(self) -> torch.Tensor:
        """[B, n, 2] current waypoint of each UAV."""
        return self._ws.CUR_xy.permute(2, 0, 1)

    def _path_direction(self) -> torch.Tensor:
        """[B, n, 2] unit direction of the current pre-planned path segment: the 'original velocity'."""
        return self._ws.PDIR.permute(2, 0, 1)

    def _snapshot(self) -> list:
        ws = self._ws
        bufs = [ws.PD, ws.HS, ws.WPI, ws.ARRF]
        return [[b.clone() for b in bufs], dict(self._metric)]

    def _restore(self, snap: list, keep: torch.Tensor) -> None:
        """Put the environments where ``keep`` [B] is True back to ``snap``."""
        ws = self._ws
        bufs, metric = snap
        for cur, old in zip([ws.PD, ws.HS, ws.WPI, ws.ARRF], bufs):
            cur.copy_(torch.where(keep, old, cur))
        self._refresh_arrival_tables()
        for k, old in metric.items():
            cur = self._metric[k]
            self._metric[k] = torch.where(keep.view(-1, *([1] * (cur.ndim - 1))), old, cur)

    def _metric_out(self) -> dict[str, torch.Tensor]:
        return dict(self._metric)

    def _pack(self, agents: dict, root: dict) -> TensorDict:
        """Output tensordict built without per-leaf validation (every shape is right by construction)."""
        dev = self.device
        root["agents"] = TensorDict._new_unsafe(agents, batch_size=self._agents_bs, device=dev)
        root["metrics"] = TensorDict._new_unsafe(self._metric_out(), batch_size=self.batch_size, device=dev)
        return TensorDict._new_unsafe(root, batch_size=self.batch_size, device=dev)

    def _record(self) -> None:
        if self.record_trajectories:
            self.history.append({
                "uav_pos": self.uav_pos.clone(), "obs_pos": self.obs_pos.clone(),
                "uav_heading": self.uav_heading.clone(), "arrived": self.arrived.clone(),
                "collision": self._metric["collision"].clone(), "steps": self._metric["steps"].clone(),
            })

    def _observe(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Observation [B, n, V, 4, 2], visibility [B, n, V] and state [B, S] from the workspace.

        Needs region ``R`` (each column's position relative to each ego UAV, and its
        displacement relative to the ego's), ``PD``, ``HU`` and the arrival tables of
        the current state; overwrites regions ``P`` and ``X``.
        """
        ws, c = self._ws, self._ws.c
        B, n, V = self.batch_size[0], self.n_uavs, self.n_objects
        # which other objects each UAV senses: within range, within the aperture, present
        torch.mul(ws.RNEW_O, ws.RNEW_O, out=ws.Q)
        torch.add(ws.Q_x, ws.Q_y, out=ws.D2N)
        torch.le(ws.D2N, c["range2"], out=ws.VIS)
        if self._use_fov:  # bearing within the aperture: rel·h >= cos(fov/2) |rel|
            torch.mul(ws.RNEW_O, ws.HU_0, out=ws.Q)
            torch.add(ws.Q_x, ws.Q_y, out=ws.DH)
            torch.sqrt(ws.D2N, out=ws.DN).mul_(c["cos_half_fov"])
            torch.ge(ws.DH, ws.DN, out=ws.VF)
            ws.VIS.mul_(ws.VF)
        torch.index_select(ws.PRESENT, 0, self._rows_o, out=ws.PR)
        ws.VIS.mul_(ws.PR3)
        # state and features: position, velocity, target, original velocity (unseen rows stay zero)
        torch.mul(ws.PD_u_xy, ws.INV_SCALE, out=ws.ST_pos_u)
        torch.mul(ws.PD_t_xy, ws.INV_SCALE, out=ws.ST_tgt)
        torch.mul(ws.PD_o_xy, ws.INV_SCALE, out=ws.ST_pos_o)
        torch.mul(ws.HU, ws.ACTF_1, out=ws.ST_vel_u)
        if ws.ST_time is not None:
            torch.mul(self._metric["steps"], -1.0 / self.max_steps, out=ws.ST_time).add_(c["one"])
        ws.OB_pos.copy_(ws.ST_pos_u)
        ws.OB_vel.copy_(ws.ST_vel_u)
        torch.sub(ws.ST_tgt, ws.ST_pos_u, out=ws.OB_tgt)
        ws.OB_ov.copy_(ws.PDIR)
        torch.mul(ws.VIS, c["inv_range"], out=ws.WR)
        torch.mul(ws.RNEW_O, ws.WR_2, out=ws.OB_rel)
        torch.mul(ws.VIS, c["inv_speed_dt"], out=ws.WV)
        torch.add(ws.RM_O, ws.PD_u_d_0, out=ws.Q)  # the other objects' displacements
        torch.mul(ws.Q, ws.WV_2, out=ws.OB_ovel)
        # (clone, not .contiguous(): at B = 1 the transposed views are already contiguous, and an
        # output must never alias the workspace)
        obs = ws.OB_T.clone(memory_format=torch.contiguous_format).view(B, n, V, 4, 2)
        visible = torch.empty(B, n, V, dtype=torch.bool, device=self.device)
        torch.gt(ws.VIS_T, c["half"], out=visible.view(B, n * V))
        return obs, visible, ws.ST_T.clone(memory_format=torch.contiguous_format)

    def _prepare_observation(self) -> None:
        """Velocities (· dt) of the UAVs and every column relative to each ego, at the current positions."""
        ws = self._ws
        self._unit_heading()
        torch.mul(ws.HU, ws.SDT, out=ws.PD_u_d)
        torch.index_select(ws.PD, 0, self._rows, out=ws.R_rows)
        ws.R.sub_(ws.PD_u_0)

    def observe(self) -> TensorDict:
        """The observation of the current state without stepping: ``("agents", "observation" | "visible")``,
        ``"state"`` and ``"metrics"`` (useful after setting positions or headings through the properties)."""
        self._prepare_observation()
        obs, visible, state = self._observe()
        return self._pack({"observation": obs, "visible": visible}, {"state": state})

    def _scenario_tables(self, sc) -> dict[str, torch.Tensor]:
        """Batch-last tables ``[..., k]`` of ``k`` sampled scenarios, with what the state derives from them."""
        n, m = self.n_uavs, self.n_obstacles
        pos = sc.uav_pos.permute(1, 2, 0)  # [n, 2, k]
        wp = sc.waypoints.permute(1, 2, 3, 0)  # [n, W, 2, k]
        seg = wp - torch.cat([pos.unsqueeze(1), wp[:, :-1]], dim=1)
        sq = seg * seg
        dirs = seg / (sq[:, :, :1] + sq[:, :, 1:]).sqrt().clamp_min(1e-6)
        ovel = sc.obstacle_vel.permute(1, 2, 0)
        # distances at spawn (B-first [k]); the sentinel when there is no pair
        up = sc.uav_pos
        k = up.shape[0]
        inf = torch.full((k,), float("inf"), device=up.device)
        if n > 1:
            d = (up[:, :, None] - up[:, None]).square().sum(-1) + torch.diag(torch.full((n,), float("inf"), device=up.device))
            d_uu = d.flatten(1).amin(1)
        else:
            d_uu = inf
        d_uo = (up[:, :, None] - sc.obstacle_pos[:, None]).square().sum(-1).flatten(1).amin(1) if m else inf
        spawn = torch.nan_to_num(torch.stack([d_uu, d_uo]).sqrt(), posinf=self._no_pair)
        return {
            "uav_pos": pos, "hs": torch.remainder(sc.uav_heading.t() + math.pi, _TWO_PI),
            "wp": torch.cat([wp, dirs], dim=2), "obs_pos": sc.obstacle_pos.permute(1, 2, 0), "ovel": ovel,
            "min_dist_u2u": spawn[0], "min_dist_u2o": spawn[1],
        }

    def _draw_scenarios(self, k: int) -> dict[str, torch.Tensor]:
        """``k`` scenarios for a partial reset, from a pool sampled in bulk (one vectorised draw serves many resets)."""
        pool = self._pool
        if pool is None or self._pool_next + k > pool["hs"].shape[-1]:
            size = max(k, 256, self.batch_size[0] // 4)
            sc = sample_scenarios(size, rng=self._rng, device=self.device, **self.scenario_kwargs)
            pool = self._pool = self._scenario_tables(sc)
            self._pool_next = 0
        a, b = self._pool_next, self._pool_next + k
        self._pool_next = b
        return {key: val[..., a:b] for key, val in pool.items()}

    def _write_scenarios(self, t: dict[str, torch.Tensor], idx) -> None:
        """Start new episodes in the environments ``idx`` (a slice or an index tensor) from tables ``t``."""
        ws = self._ws
        ws.PD_u_xy[..., idx] = t["uav_pos"]
        ws.start[..., idx] = t["uav_pos"]
        ws.HS_2[:, idx] = t["hs"]
        ws.WP[..., idx] = t["wp"]
        ws.PD_o_xy[..., idx] = t["obs_pos"]
        ws.OVEL[..., idx] = t["ovel"]
        ws.PD_o_d[..., idx] = t["ovel"] * self.dt
        ws.ST_vel_o[..., idx] = t["ovel"] / self.uav_speed
        ws.CUR[..., idx] = t["wp"][:, :1]
        ws.PD_t_xy[..., idx] = t["wp"][:, 0, :2]
        ws.WPI[:, idx] = 0
        for buf, val in ((ws.ARRF, 0.0), (ws.ACTF, 1.0), (ws.TS, self.max_turn), (ws.SDT, self._speed_dt),
                         (ws.PRESENT_u, 1.0), (ws.PEN_u, 0.0), (ws.NOTLAST, float(self.n_waypoints > 1))):
            buf[..., idx] = val

    # ------------------------------------------------------------------ TorchRL API
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        B, n = self.batch_size[0], self.n_uavs
        dev = self.device
        mask = None
        if tensordict is not None:
            mask = tensordict.get("_reset", None)
            if mask is not None:
                mask = mask.reshape(B)
        full = mask is None or bool(mask.all())
        if full:
            t = self._scenario_tables(sample_scenarios(B, rng=self._rng, device=dev, **self.scenario_kwargs))
            self._write_scenarios(t, slice(None))
            self._metric = self._zero_metrics()
            self._metric["min_dist_u2u"], self._metric["min_dist_u2o"] = t["min_dist_u2u"], t["min_dist_u2o"]
        else:
            idx = mask.nonzero().squeeze(-1)
            if idx.numel():
                t = self._draw_scenarios(idx.numel())
                self._write_scenarios(t, idx)
                self._metric = {
                    key: (val.index_copy(0, idx, t[key]) if key in ("min_dist_u2u", "min_dist_u2o")
                          else val.index_fill(0, idx, 0))
                    for key, val in self._metric.items()
                }
        self._prepare_observation()
        obs, visible, state = self._observe()
        if self.record_trajectories and (full or bool(mask[0])):
            self.history = []
            self._record()
        false = torch.zeros(B, 1, dtype=torch.bool, device=dev)
        return self._pack(
            {"observation": obs, "visible": visible, "individual_reward": torch.zeros(B, n, 1, device=dev)},
            {"state": state, "done": false, "terminated": false.clone(), "truncated": false.clone()},
        )

    def _make_scalar_views(self) -> tuple[list, list]:
        """(size, stride, offset) of each output inside the two flat tensors of the scalar step."""
        n, V, S = self.n_uavs, self.n_objects, self.state_dim
        floats = [(1, n, V, 4, 2), (1, S), (1, n, 1), (1, n, 1), (1, n), (1, n), (1,), (1,), (1,)]
        flags = [(1, n, V), (1, 1), (1, 1), (1, 1), (1,), (1,)]
        out = []
        for shapes in (floats, flags):
            specs, offset = [], 0
            for shape in shapes:
                stride = torch.empty(shape).stride()
                specs.append((shape, stride, offset))
                offset += math.prod(shape)
            out.append(specs)
        return out[0], out[1]

    def _step_scalar(self, action: torch.Tensor) -> TensorDictBase:
        n, V, S = self.n_uavs, self.n_objects, self.state_dim
        a = action.reshape(-1).tolist()
        if not all(math.isfinite(x) for x in a):
            raise ValueError("SwarmAvoidanceEnv.step: action contains NaN or inf; allowed: finite values in [-1, 1]")
        a = [1.0 if x > 1.0 else (-1.0 if x < -1.0 else x) for x in a]  # documented clamp
        met = self._metric
        cached = self._py_metric
        if cached is not None and cached[0] is met:  # the values this path wrote last step
            path0, energy0, ep0, uu0, uo0, steps0, coll0, succ0 = cached[1]
        else:
            path0, energy0 = met["path_length"].view(-1).tolist(), met["energy"].view(-1).tolist()
            ep0, uu0, uo0 = met["episode_reward"].item(), met["min_dist_u2u"].item(), met["min_dist_u2o"].item()
            steps0, coll0, succ0 = met["steps"].item(), bool(met["collision"].item()), bool(met["success"].item())
        steps = steps0 + 1
        o = scalar_step(self, a, steps)
        path = [p + d for p, d in zip(path0, o["sdt"])]
        energy = [e + d for e, d in zip(energy0, o["turn"])]
        ep_rew = ep0 + o["team"]
        no_pair = self._no_pair
        mind_uu = min(uu0, math.sqrt(o["min_uu"]) if o["min_uu"] < math.inf else no_pair)
        mind_uo = min(uo0, math.sqrt(o["min_uo"]) if o["min_uo"] < math.inf else no_pair)
        timed_out = steps >= self.max_steps
        term = o["hit"] or o["success"] or (self._exit_terminates and o["outside"]) or (self._timeout_terminates and timed_out)
        trunc = not term and (timed_out or o["outside"])
        coll, succ = coll0 or o["hit"], succ0 or o["success"]
        flat = f32(o["obs"] + o["state"] + o["r"] + [o["team"]] * n + path + energy + [ep_rew, mind_uu, mind_uo])
        obs, state, ri, team, pl, en, er, muu, muo = (flat.as_strided(*spec) for spec in self._scalar_views[0])
        flags = bools(o["vis"] + [term, trunc, term or trunc, coll, succ])
        visible, terminated, truncated, done, collision, success = (flags.as_strided(*spec)
                                                                     for spec in self._scalar_views[1])
        self._metric = {
            "min_dist_u2o": muo, "min_dist_u2u": muu, "collision": collision, "success": success,
            "path_length": pl, "energy": en, "episode_reward": er, "steps": i64([steps]),
        }
        # float32 round trip, so the cache holds exactly what the tensors hold
        f = flat[-(2 * n + 3):].tolist()
        self._py_metric = (self._metric, (f[:n], f[n:2 * n], f[2 * n], f[2 * n + 1], f[2 * n + 2], steps, coll, succ))
        self._record()
        return self._pack(
            {"observation": obs, "visible": visible, "individual_reward": ri, "reward": team},
            {"state": state, "done": done, "terminated": terminated, "truncated": truncated},
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B, n, m = self.batch_size[0], self.n_uavs, self.n_obstacles
        ws, c = self._ws, self._ws.c
        action = tensordict.get(("agents", "action"))
        if action.shape != self._action_shape:
            raise ValueError(f"SwarmAvoidanceEnv.step: ('agents', 'action') has shape {list(action.shape)}; "
                             f"allowed: {list(self._action_shape)} (batch, UAVs, 1), as action_spec says")
        if self.use_scalar_step and tensordict.get("_step", None) is None:
            return self._step_scalar(action)
        action = action.view(B, n)
        if not math.isfinite(float(action.sum())) and not bool(torch.isfinite(action).all()):
            raise ValueError("SwarmAvoidanceEnv.step: action contains NaN or inf; allowed: finite values in [-1, 1]")
        partial = tensordict.get("_step", None)
        snap = None
        if partial is not None:
            partial = partial.reshape(B)
            if bool(partial.all()):
                partial = None
            else:
                snap = self._snapshot()
        torch.clamp(action, -1.0, 1.0, out=ws.A_T)  # documented clamp: policies may overshoot

        # turn, then the displacement over this step
        torch.mul(ws.A, ws.TS, out=ws.TURN)
        ws.HS_2.add_(ws.TURN)
        torch.remainder(ws.HS, c["two_pi"], out=ws.HS)
        self._unit_heading()
        torch.mul(ws.HU, ws.SDT, out=ws.PD_u_d)

        # swept distances of every UAV to every other object and to its own target, in one pass
        torch.index_select(ws.PD, 0, self._rows, out=ws.R_rows)
        ws.R.sub_(ws.PD_u_0)  # (rel position, rel displacement) [V, n, 4, B]
        torch.mul(ws.R5, ws.RM_2, out=ws.P)
        ws.PRD_x.add_(ws.PRD_y)  # (rel·rm, rm·rm)
        ws.P2_a.clamp_min_(1e-12)
        ws.P2_b.div_(ws.P2_a).clamp_(-1.0, 0.0)  # −τ* of the closest approach
        torch.addcmul(ws.REL, ws.RM, ws.T_2, value=-1.0, out=ws.CL)
        ws.CL.square_()
        ws.CL_x.add_(ws.CL_y)  # squared swept distances [V, n, B]

        # collisions (pairs with an arrived UAV carry +inf)
        torch.index_select(ws.PEN, 0, self._rows_o, out=ws.PPR)
        torch.add(ws.PPR3, ws.PEN_u_0, out=ws.PP)
        torch.add(ws.D2_O, ws.PP, out=ws.D2C)
        if n > 1:
            torch.amin(ws.D2C_uu, 0, out=ws.MM_uu)
        if m > 0:
            torch.amin(ws.D2C_uo, 0, out=ws.MM_uo)
        torch.lt(ws.MM, ws.THR2, out=ws.HITS)
        torch.amax(ws.HITS, 0, out=ws.HIT)

        # r_i: alignment of the flown direction with the target direction (or the path)
        if self.reward_direction == "target":
            torch.mul(ws.REF, ws.HU, out=ws.V2)
            torch.add(ws.V2_x, ws.V2_y, out=ws.RH)
            torch.mul(ws.REF, ws.REF, out=ws.V2)
            torch.add(ws.V2_x, ws.V2_y, out=ws.RN).sqrt_().clamp_min_(1e-6)
            torch.div(ws.RH, ws.RN, out=ws.RI)
        else:
            torch.mul(ws.HU, ws.PDIR, out=ws.V2)
            torch.add(ws.V2_x, ws.V2_y, out=ws.RI)
        torch.addcmul(ws.ARRF, ws.RI, ws.ACTF, out=ws.RI)  # arrived UAVs score 1
        torch.abs(ws.TURN, out=ws.ABST)  # (arrived UAVs do not turn)
        if self.r_energy:
            ws.RI.sub_(ws.ABST, alpha=self.r_energy)
        if self.reward_mode == "ave":
            torch.sum(ws.RI, 0, out=ws.TEAM).mul_(c["inv_n"])
        else:
            torch.amin(ws.RI, 0, out=ws.TEAM)

        # metrics that use this step's motion (before the arrival tables change)
        met = self._metric
        path_length = met["path_length"] + ws.SDT_T
        energy = met["energy"] + ws.ABST_T

        # waypoints: an intermediate one counts when passed, the final target within the radius
        ws.REL.add_(ws.RM)  # relative positions after the move
        torch.le(ws.D2_T, c["target_r2"], out=ws.NEAR)
        torch.mul(ws.RNEW_T, ws.PDIR, out=ws.V2)
        torch.add(ws.V2_x, ws.V2_y, out=ws.PS)
        torch.le(ws.PS, c["zero"], out=ws.PASSED)
        torch.mul(ws.PASSED, ws.NOTLAST, out=ws.X)
        torch.maximum(ws.X, ws.NEAR, out=ws.X).mul_(ws.ACTF)  # reached
        ws.PD_xy.add_(ws.PD_d)  # move
        if float(ws.X.sum()) > 0:
            torch.mul(ws.X, ws.NOTLAST, out=ws.ADV)
            ws.X.sub_(ws.ADV)  # reached the final target
            ws.ARRF.add_(ws.X)
            ws.WPI.add_(ws.ADV.long())
            self._refresh_arrival_tables()
        steps = torch.add(met["steps"], ws.ONE_L)

        torch.amin(ws.ARRF, 0, out=ws.ALLARR)
        torch.gt(ws.ALLARR, ws.HIT, out=ws.SUCC)  # all arrived and no collision
        ws.TEAM.add_(ws.HIT, alpha=self.r_collide).add_(ws.SUCC, alpha=self.r_target)
        if self.absorbing_success:
            ws.TEAM.addcmul_(ws.SUCC, torch.sub(ws.MAXSTEPS, steps))
        torch.lt(ws.PD_u_xy, c["zero"], out=ws.O1)
        torch.gt(ws.PD_u_xy, ws.ARENA, out=ws.O2)
        ws.O1.add_(ws.O2).mul_(ws.ACTF_1)
        torch.amax(ws.O1_f, 0, out=ws.OUTANY)
        if self.r_exit:
            ws.TEAM.add_(ws.OUTANY, alpha=self.r_exit)
        torch.ge(steps, ws.MAXSTEPS, out=ws.TT)
        torch.maximum(ws.HIT, ws.SUCC, out=ws.TERM)
        if self._timeout_terminates:
            torch.maximum(ws.TERM, ws.TT, out=ws.TERM)
        torch.maximum(ws.TT, ws.OUTANY, out=ws.TT)
        if self._exit_terminates:
            torch.maximum(ws.TERM, ws.OUTANY, out=ws.TERM)
        terminated = torch.gt(ws.TERM_1, c["half"])
        truncated = torch.gt(ws.TT_1, ws.TERM_1)
        done = torch.logical_or(terminated, truncated)

        torch.sqrt(ws.MM, out=ws.SQ).nan_to_num_(posinf=self._no_pair)
        self._metric = {
            "min_dist_u2o": torch.minimum(met["min_dist_u2o"], ws.SQ_uo),
            "min_dist_u2u": torch.minimum(met["min_dist_u2u"], ws.SQ_uu),
            "collision": torch.logical_or(met["collision"], torch.gt(ws.HIT, c["half"])),
            "success": torch.logical_or(met["success"], torch.gt(ws.SUCC, c["half"])),
            "path_length": path_length, "energy": energy, "episode_reward": met["episode_reward"] + ws.TEAM,
            "steps": steps,
        }
        obs, visible, state = self._observe()
        individual = ws.RI_T.clone(memory_format=torch.contiguous_format)
        team = ws.TEAM_X.clone(memory_format=torch.contiguous_format)
        if snap is not None:
            self._restore(snap, ~partial)
        self._record()
        return self._pack(
            {"observation": obs, "visible": visible, "individual_reward": individual, "reward": team},
            {"state": state, "done": done, "terminated": terminated, "truncated": truncated},
        )

    # ------------------------------------------------------------------ extras
    def path_following_action(self) -> torch.Tensor:
        """Action [B, n, 1] that turns each UAV toward its current waypoint (straight flight along its path)."""
        ws = self._ws
        to_target = ws.PD_t_xy - ws.PD_u_xy  # [n, 2, B]
        desired = torch.atan2(to_target[:, 1], to_target[:, 0])
        turn = wrap_angle(desired - (ws.HS_2 - math.pi))
        return (turn / self.max_turn).clamp(-1.0, 1.0).t().unsqueeze(-1).contiguous()

    def render(self, env_index: int = 0, **kwargs):
        """RGB image [H, W, 3] uint8 of one environment (see :func:`code_torchrl.envs.render.render_scene`)."""
        from .render import render_scene

        return render_scene(self, env_index=env_index, **kwargs)
