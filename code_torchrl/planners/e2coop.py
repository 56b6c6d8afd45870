"""E2Coop (Huang, Zhang & Huang, ICAPS 2021) in torch, by default as its authors' code runs.

The authors published MATLAB code (github.com/sunningshore/E2Coop, ``runmeE2Coop.m``,
``SpeciesPSO.m``, ``snakeCostFun.m``, ``OvalMapWeights.m``, ``ExternalEnergyField.m``; no
licence). It was read to learn what each step does; nothing of it is copied here. Every
step has the authors' variant (the default, ``variant="authors"``) and the variant this
project used before (``variant="project"``); each step can also be chosen on its own
(``trigger=``, ``field=``, ``arc=``, ``cost=``, ``pso=``, ``init=``, see
:data:`STEP_CHOICES`). Everything is vectorised over particles and avoiding UAVs (of all
environments) at once; only the PSO iterations are a Python loop.

Per call, for every UAV of every environment:

1. **Trigger** — ``authors``: a UAV avoids while an intruder is within
   ``50 + guard + |v_intruder|`` and still ahead of it (positive projection on the UAV's
   mission direction, start → target). Other swarm members never trigger avoidance.
   ``closing`` (project): the same distance test, "ahead" with respect to the current
   waypoint, plus "closing on the path-following velocity", and also triggered by a
   member within ``member_distance`` that is closing. UAVs that do not avoid fly their
   path (the environment's path following).
2. **Potential field** — ``authors``: a field image with one pixel per ``pixel`` metres
   (1 m: the authors' 300 × 300 image is our 300 m arena). Every source at its pixel
   (rounded position) adds ``w(d) = (max(d, guard) + 10 α)^-2``, normalised to a maximum
   of 1 over the image and scaled by an intensity: an intruder, where it will be at the end
   of the step, ``10 · max(|v|, swarm_speed)`` times the 1-based step count of the
   episode; the swarm's virtual centre (``2 · formation radius`` ahead of the formation's
   centre, moving toward the destination at the UAVs' step length), one source of
   ``10 · swarm_speed`` with guard ``swarm_guard`` = 5 m for each of its past positions.
   The field is frozen over the step. ``members`` (project): an analytic field of the
   obstacles (``10 · |v|``, so a static obstacle has none) and of the other members
   (``10 · relative speed``), the sources moving along the arc.
3. **External energy** — the UAV's own potential ``U0`` thresholds the field, and the
   Gaussian-derivative edge magnitude (σ = √2 px) of that mask is the external energy.
   ``authors``: on the image, in a window around the UAV that covers every sample point
   (the same numbers as the full image away from the arena border), sampled bilinearly;
   zero outside the image. ``members``: the same response computed analytically from the
   field and its gradient (``φ_σ((U − U0) / |∇U|)``).
4. **Arc** — ``authors``: a circular arc from the UAV with absolute initial heading
   ``ω`` on a 1° grid over 0°…349° and curvature ``κ`` on a 350-point grid over
   ``±π/ΔS`` (particles move continuously in grid-index space, read by linear
   interpolation), sampled at 100 points of which the cost reads every tenth (10 points)
   together with 10 points of the previous step's arc. ``relative`` (project): ``ω``
   within the current heading ± ``max_turn``, ``n_points`` samples, the previous step
   as one point behind the UAV.
5. **Cost** — ``E = 0.5 · E_curv − 0.5 · Σ E_ext`` with
   ``E_curv = Σ ‖p_{k+1} − 2 p_k + p_{k−1}‖`` (pixels) over the previous and the
   candidate samples; ``authors`` sums ``E_ext`` over all of them. ``penalised``
   (project) adds ``collision_weight · Σ relu(1 − d / (d_safe + safety_margin))`` over the
   candidate points and the predicted obstacles and members.
6. **PSO** — ``authors``: 200 particles × 100 iterations,
   ``v ← w v + c1 r1 (pbest − x) + c2 r2 (g̃ − x)``, ``c1 = c2 = χ · 2.05 ≈ 1.496``, no
   velocity clamp, positions clamped to the grid; personal bests start with cost 0
   without evaluation (only a negative cost replaces them; when none is ever found the
   first particle's start is returned); after every iteration the global best is copied
   and jittered by one Gaussian number times a tenth of the grid (``g̃``, the attractor of
   the next update; the returned best is the unjittered one); the inertia is 0.9 in the
   first iteration and 0 after it — in the authors' code the adaptive weight
   ``1 / (1 + 1.5 · 10^(−2.6 f))`` of each iteration is written into that iteration's own
   slot after it has been used, so it never acts. ``adaptive``: the same PSO with that
   adaptive weight acting from the second iteration (what the code means to do).
   ``constricted`` (project): constriction χ on the whole update, inertia falling
   linearly ``inertia[0] → inertia[1]``, velocities clamped, evaluated start, the
   jittered global best evaluated as an extra particle.
7. **Initial guess** — ``authors``: as the authors' code runs, the heading index starts
   at ``N(0, 1)`` (clamped to the grid: ω ≈ 0°) and the curvature index at
   ``N(atan(y / x) in degrees, 1)`` of an absolute position (that of the k-th UAV of the
   swarm for the k-th avoiding one): its snake prediction is read before it is computed
   (from a zero array) and the two columns are swapped.
   ``heading`` (project): around the current heading and the previous curvature
   (``init_spread`` of the box), one particle exactly there and one on the path heading.
8. **Action** — the environment flies straight for ``dt``, so the chosen arc is flown as
   its chord: heading change ``ω − θ + κ ΔS / 2`` (counter-clockwise κ), divided by
   ``max_turn`` and clamped to ``[-1, 1]``.

Deviations from the authors' code that remain with ``variant="authors"`` (and why):

- the UAVs fly the arc's chord with the environment's turn limit (±90° per step) at the
  environment's fixed speed, so the arc length ``ΔS`` is ``uav_speed · dt`` — the authors'
  code flies the arc itself, any heading, with ``ΔS = max(v_intruder, 5)``
  (``code_torchrl.envs.presets`` rebuilds their test with that step length);
- the previous arc is rebuilt from the previous curvature so that its chord is the
  heading actually flown (the flown path of the environment), not the planned arc, and
  always with the length ``uav_speed · dt`` (where a scenario scales a UAV's step, e.g.
  the authors' 5 m formation step before it starts avoiding, theirs reads the arc flown);
- UAVs that do not avoid follow their pre-planned path to their target (the task), where
  the authors' fly toward the destination and, once past the intruder, back to their
  formation slot; the authors' UAV–UAV separation by an altitude PSO has no 2-D
  counterpart, so swarm members are not avoided at all (as in the authors' 2-D plane);
- with several intruders the trigger tests each one (within its start distance and ahead);
  "ahead" is measured along each UAV's start → target direction (the authors': toward
  the point (350, 350), 2–3° off that on their test);
- on the CoDe task the virtual centre is placed from the spawn formation and moves
  straight toward the targets' centre, whatever the bends of the pre-planned paths;
- the image is built only in a window around each avoiding UAV, and beyond the arena
  border the field is extended analytically instead of the authors' mirrored padding;
- the virtual centre moves one UAV step per step (``centre_step=None``); the authors'
  script moves it ``max(v, 5)`` in the first step and 5 m after it (it sets every
  non-avoiding UAV's step to 5 m in the first step, and the centre moves at their mean
  step); ``centre_step=5`` gives that trail, which fits only where the UAVs fly the authors'
  per-UAV steps as well (``E2CoopAuthorsEpisode(steps="authors")`` on their test, see
  docs/results/e2coop.md): on the task every UAV flies one UAV step;
- the virtual centre stops at the destination instead of oscillating around it, and the
  curvature grid index stops at 350 (the authors' bound of 360 reads outside the grid,
  which gives NaN costs that never win);
- the global-best jitter draws one Gaussian number per call for all UAVs planned in it
  (the authors: one per iteration for the UAVs of one swarm, the same thing at batch 1).

Why one file of this length: it is one planner whose steps share the per-call context and
each step's two variants stand side by side; a fifth of the lines is this account of
how it follows and where it departs from the authors' code.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase

from code_torchrl.envs.physics import unit, wrap_angle

from .base import Policy, done_rows

STEP_CHOICES: dict[str, tuple[str, ...]] = {
    "trigger": ("authors", "closing"),
    "field": ("authors", "members"),
    "arc": ("authors", "relative"),
    "cost": ("authors", "penalised"),
    "pso": ("authors", "adaptive", "constricted"),
    "init": ("authors", "heading"),
}


@dataclass(frozen=True)
class E2CoopSteps:
    """Which variant of each E2Coop step runs (see the module docstring)."""

    trigger: str = "authors"
    field: str = "authors"
    arc: str = "authors"
    cost: str = "authors"
    pso: str = "authors"
    init: str = "authors"

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value not in STEP_CHOICES[f.name]:
                raise ValueError(f"E2CoopPolicy: {f.name}={value!r} is invalid; "
                                 f"allowed: {' | '.join(STEP_CHOICES[f.name])}")


VARIANTS: dict[str, E2CoopSteps] = {
    "authors": E2CoopSteps(),
    "project": E2CoopSteps(trigger="closing", field="members", arc="relative", cost="penalised",
                           pso="constricted", init="heading"),
}

GRID = 350  # grid points of ω (0°…349°) and κ (±π/ΔS) in the authors' arc
PREV_SAMPLES = 10  # previous-arc and candidate samples the authors' cost reads (every tenth of 100)


def constriction(phi1: float, phi2: float) -> float:
    """Clerc–Kennedy constriction coefficient χ = 2 / |2 - φ - sqrt(φ² - 4φ)|, φ = φ1 + φ2 > 4."""
    phi = phi1 + phi2
    if phi <= 4:
        raise ValueError(f"phi1 + phi2 = {phi} must exceed 4 for the constriction coefficient")
    return 2.0 / abs(2.0 - phi - math.sqrt(phi * phi - 4.0 * phi))


def edge_kernels(sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Separable factors of the Gaussian-derivative kernel on ``floor(-3σ) … ceil(3σ)``: (derivative, smoothing)."""
    x = torch.arange(math.floor(-3 * sigma), math.ceil(3 * sigma) + 1, dtype=torch.float32)
    g = torch.exp(-x * x / (2 * sigma * sigma))
    return -x / (2 * math.pi * sigma ** 4) * g, g


class E2CoopPolicy(Policy):
    """E2Coop planner (see the module docstring for the steps and their variants).

    Args:
        variant: ``"authors"`` (default) or ``"project"``: the variant of every step.
        trigger, field, arc, cost, pso, init: override one step's variant (``None``: the variant's).
        particles, iterations: PSO size (the authors': 200 × 100).
        n_points: samples per arc of the ``relative`` arc (the ``authors`` arc reads 10 + 10).
        alpha: field offset α in ``w(d) = (max(d, guard) + 10 α)^-2``.
        guard: plateau radius of the intruders' field (default: the env's ``d_obs``; the authors' 10).
        swarm_guard, swarm_speed: plateau radius and speed of the virtual swarm centre's field (5 m, 10 m/step).
        centre_step: metres the virtual centre moves per step after the first (``None``: the UAV step
            length; the authors' test: 5, their formation speed, see ``code_torchrl.envs.presets``).
        start_distance: detection distance (default ``50 + guard + intruder speed``).
        member_distance: member detection distance of the ``closing`` trigger (default ``d_v2v + 1.5 ΔS``).
        pixel: metres per pixel of the field image; σ = √2 px.
        phi1, phi2: acceleration coefficients (``c = χ φ`` in the authors' PSO, χ on the whole update otherwise).
        inertia, jitter: linear inertia (start, end) and global-best jitter of the ``constricted`` PSO.
        init_spread: std of the ``heading`` initial particles (fraction of the box).
        collision_weight, safety_margin: the ``penalised`` cost's safety term.
        seed: seed of the planner's own random generator.
    """

    needs_env = True
    name = "e2coop"

    def __init__(
        self,
        variant: str = "authors",
        *,
        trigger: str | None = None,
        field: str | None = None,
        arc: str | None = None,
        cost: str | None = None,
        pso: str | None = None,
        init: str | None = None,
        particles: int = 200,
        iterations: int = 100,
        n_points: int = 20,
        alpha: float = 0.95,
        guard: float | None = None,
        swarm_guard: float = 5.0,
        swarm_speed: float = 10.0,
        centre_step: float | None = None,
        start_distance: float | None = None,
        member_distance: float | None = None,
        pixel: float = 1.0,
        phi1: float = 2.05,
        phi2: float = 2.05,
        inertia: tuple[float, float] = (0.9, 0.4),
        jitter: float = 0.02,
        init_spread: float = 0.3,
        collision_weight: float = 1.0,
        safety_margin: float = 10.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"E2CoopPolicy: variant={variant!r} is invalid; allowed: {' | '.join(VARIANTS)}")
        if particles < 2 or iterations < 0 or n_points < 2:
            raise ValueError(f"E2CoopPolicy: particles={particles} (>= 2), iterations={iterations} (>= 0), "
                             f"n_points={n_points} (>= 2)")
        if pixel <= 0 or swarm_guard < 0 or swarm_speed < 0:
            raise ValueError(f"E2CoopPolicy: pixel={pixel} (> 0), swarm_guard={swarm_guard} (>= 0), "
                             f"swarm_speed={swarm_speed} (>= 0)")
        if centre_step is not None and not (math.isfinite(centre_step) and centre_step >= 0):
            raise ValueError(f"E2CoopPolicy: centre_step={centre_step!r} is invalid; "
                             "allowed: None or a finite number >= 0 (m per step)")
        overrides = {k: v for k, v in dict(trigger=trigger, field=field, arc=arc, cost=cost, pso=pso, init=init).items()
                     if v is not None}
        self.steps = replace(VARIANTS[variant], **overrides)
        self.variant = variant
        if overrides and self.steps != VARIANTS[variant]:
            self.name = f"e2coop[{variant}:" + ",".join(f"{k}={v}" for k, v in overrides.items()) + "]"
        elif variant != "authors":
            self.name = f"e2coop[{variant}]"
        self.particles, self.iterations, self.n_points = int(particles), int(iterations), int(n_points)
        self.alpha, self.guard_arg = float(alpha), guard
        self.swarm_guard, self.swarm_speed = float(swarm_guard), float(swarm_speed)
        self.centre_step = None if centre_step is None else float(centre_step)
        self.start_distance_arg, self.member_distance_arg = start_distance, member_distance
        self.pixel = float(pixel)
        self.sigma = math.sqrt(2.0)  # pixels
        self.phi1, self.phi2 = float(phi1), float(phi2)
        self.chi = constriction(self.phi1, self.phi2)
        self.inertia = (float(inertia[0]), float(inertia[1]))
        self.jitter, self.init_spread = float(jitter), float(init_spread)
        self.collision_weight, self.safety_margin = float(collision_weight), float(safety_margin)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        self.prev_kappa: torch.Tensor | None = None
        self.last_avoiding: torch.Tensor | None = None
        # the arcs chosen in the last call: rows, UAVs, initial heading ω, counter-clockwise κ (each [K])
        self.last_arcs: tuple[torch.Tensor, ...] | None = None
        d, s = edge_kernels(self.sigma)
        self._k_d, self._k_s, self._k_r = d, s, (d.numel() - 1) // 2

    # ------------------------------------------------------------------ setup
    def bind(self, env) -> "E2CoopPolicy":
        super().bind(env)
        e = self.env
        self.generator = torch.Generator(device=e.device).manual_seed(self.seed)
        self.guard = float(self.guard_arg) if self.guard_arg is not None else e.d_obs
        self.step_length = e.uav_speed * e.dt
        self.kappa_max = math.pi / self.step_length
        self.member_distance = (float(self.member_distance_arg) if self.member_distance_arg is not None
                                else e.d_v2v + 1.5 * self.step_length)
        self.prev_kappa = torch.zeros(e.batch_size[0], e.n_uavs, device=e.device)
        self.image_size = (math.ceil(e.arena[0] / self.pixel), math.ceil(e.arena[1] / self.pixel))
        self._k_d, self._k_s = self._k_d.to(e.device), self._k_s.to(e.device)
        return self

    def reset_rows(self, mask: torch.Tensor | None) -> None:
        if self.prev_kappa is None:
            return
        if mask is None:
            self.prev_kappa.zero_()
        else:
            self.prev_kappa[mask] = 0.0

    def _start_distance(self, speed: torch.Tensor) -> torch.Tensor:
        if self.start_distance_arg is not None:
            return torch.full_like(speed, float(self.start_distance_arg))
        return 50.0 + self.guard + speed

    # ------------------------------------------------------------------ trigger
    def avoiding(self, done: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, n]`` bool: which UAVs avoid at this step."""
        e = self._require_env()
        active = ~e.arrived
        if self.steps.trigger == "authors":
            threat = self._authors_trigger()
        else:
            threat = self._closing_trigger(active)
        avoid = active & threat
        if done is not None:
            avoid = avoid & ~done[:, None]
        return avoid

    def _authors_trigger(self) -> torch.Tensor:
        e = self.env
        if not e.n_obstacles:
            return torch.zeros(e.batch_size[0], e.n_uavs, dtype=torch.bool, device=e.device)
        pos = e.uav_pos
        mission = e.waypoints[:, :, -1] - e.start_pos
        mission = mission / mission.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        rel = e.obs_pos[:, None] - pos[:, :, None]  # [B, n, m, 2]
        near = rel.norm(dim=-1) <= self._start_distance(e.obs_vel.norm(dim=-1) * e.dt)[:, None]
        ahead = (rel * mission[:, :, None]).sum(-1) >= 0
        return (near & ahead).any(-1)

    def _closing_trigger(self, active: torch.Tensor) -> torch.Tensor:
        e = self.env
        pos, head = e.uav_pos, e.uav_heading
        v_now = unit(head) * e.uav_speed * active.unsqueeze(-1)
        path_turn = e.path_following_action().squeeze(-1) * e.max_turn
        v_path = unit(head + path_turn) * e.uav_speed
        to_wp = e.current_waypoint - pos
        dir_wp = to_wp / to_wp.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        # obstacles [B, n, m]
        rel = e.obs_pos[:, None] - pos[:, :, None]
        d = rel.norm(dim=-1)
        ahead = (rel * dir_wp[:, :, None]).sum(-1) > 0
        closing = (rel * (e.obs_vel[:, None] - v_path[:, :, None])).sum(-1) < 0
        start = self._start_distance(torch.full_like(d, e.obstacle_speed))
        threat = ((d < start) & ahead & closing).any(-1) if e.n_obstacles else torch.zeros_like(active)
        # swarm members [B, n, n]
        rel_u = pos[:, None, :] - pos[:, :, None]
        d_u = rel_u.norm(dim=-1)
        closing_u = (rel_u * (v_now[:, None, :] - v_path[:, :, None])).sum(-1) < 0
        other = active[:, None, :] & ~torch.eye(e.n_uavs, dtype=torch.bool, device=e.device)
        return threat | ((d_u < self.member_distance) & closing_u & other).any(-1)

    # ------------------------------------------------------------------ arcs
    # Coordinates are kept as separate x / y tensors: reductions over 2-vectors and over a
    # short trailing axis are slow on a CPU, element-wise work over large planes is not.
    def _omega_kappa(self, u: torch.Tensor, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Initial heading ω and counter-clockwise curvature κ [K, P] of particles ``u`` [K, P, 2] in [-1, 1]."""
        if self.steps.arc == "authors":
            omega = torch.deg2rad((u[..., 0] + 1.0) * (0.5 * (GRID - 1)))  # grid index 1…350 → 0°…349°
            # the authors' κ > 0 turns clockwise
            return omega, -u[..., 1] * self.kappa_max
        return theta[:, None] + u[..., 0] * self.env.max_turn, u[..., 1] * self.kappa_max

    def _to_box(self, omega: torch.Tensor, kappa: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
        """Particle coordinates [K, 2] of an arc with initial heading ω and curvature κ (inverse of the above)."""
        if self.steps.arc == "authors":
            deg = torch.rad2deg(torch.remainder(omega, 2 * math.pi))
            return torch.stack([deg / (0.5 * (GRID - 1)) - 1.0, -kappa / self.kappa_max], -1).clamp(-1.0, 1.0)
        return torch.stack([wrap_angle(omega - theta) / self.env.max_turn, kappa / self.kappa_max], -1).clamp(-1.0, 1.0)

    @staticmethod
    def _arc_points(x0, y0, omega, kappa, s):
        """Points (x, y) of arcs from (x0, y0) [K] with ω, κ [K, P] at arc lengths ``s`` [N] → [K, P, N]."""
        ks = kappa[..., None] * s
        chord = s * torch.sinc(ks / (2 * math.pi))  # = 2 sin(κs/2)/κ, exact at κ = 0
        direction = omega[..., None] + ks / 2
        return x0[:, None, None] + chord * torch.cos(direction), y0[:, None, None] + chord * torch.sin(direction)

    def _points(self, u, ctx):
        """Sample points (x, y) [K, P, N'] and their times [N'] for the cost; ``ctx["first"]`` = first candidate."""
        omega, kappa = self._omega_kappa(u, ctx["theta"])
        p0 = ctx["p0"]
        px, py = self._arc_points(p0[:, 0], p0[:, 1], omega, kappa, ctx["s"])
        K, P = u.shape[:2]
        prev_x, prev_y = ctx["prev_x"], ctx["prev_y"]  # [K, M]
        cx = torch.cat([prev_x[:, None].expand(K, P, -1), px], 2)
        cy = torch.cat([prev_y[:, None].expand(K, P, -1), py], 2)
        return cx, cy

    # ------------------------------------------------------------------ fields
    def _field_members(self, px, py, ctx, times, with_penalty: bool = False):
        """Analytic potential U, |∇U| and (optionally) the safety penalty at points (x, y) [K, P, N] at
        ``times`` [N]."""
        g, a = self.guard, 10.0 * self.alpha
        sx, sy = ctx["src_x"], ctx["src_y"]  # [S, K]
        vx, vy = ctx["src_vx"], ctx["src_vy"]
        cx = (sx[..., None] + vx[..., None] * times)[:, :, None, :]  # [S, K, 1, N]
        cy = (sy[..., None] + vy[..., None] * times)[:, :, None, :]
        dx, dy = px - cx, py - cy  # [S, K, P, N]
        d = torch.sqrt(dx * dx + dy * dy).clamp_min_(1e-6)
        inv = 1.0 / (d.clamp_min(g) + a)
        scale = ((g + a) ** 2 * ctx["src_scale"])[:, :, None, None]  # [S, K, 1, 1]
        w = scale * inv * inv
        U = w.sum(0)
        coef = torch.where(d > g, -2.0 * w * inv / d, torch.zeros_like(d))
        gx, gy = (coef * dx).sum(0), (coef * dy).sum(0)
        gnorm = torch.sqrt(gx * gx + gy * gy)
        penalty = None
        if with_penalty:
            penalty = torch.relu(1.0 - d * ctx["src_inv_safe"][:, :, None, None]).sum(0)
        return U, gnorm, penalty

    def _eext(self, px, py, ctx):
        """External energy [K, P, N'] at the cost's sample points."""
        if self.steps.field == "authors":
            return self._sample_window(ctx["eext"], px, py, ctx["win0"])
        U, gnorm, _ = self._field_members(px, py, ctx, ctx["times"])
        s_px = (U - ctx["U0"][:, None, None]) / gnorm.clamp_min(1e-9) / self.pixel
        return torch.exp(-0.5 * (s_px / self.sigma) ** 2) / (self.sigma * math.sqrt(2 * math.pi))

    def _sample_window(self, img, px, py, win0):
        """Bilinear samples of window images ``img`` [K, H, W] (pixel (0, 0) at pixel coords ``win0`` [K, 2]),
        zero outside the image."""
        K, H, W = img.shape
        gx = (px / self.pixel - win0[:, 0, None, None]) / max(W - 1, 1) * 2 - 1
        gy = (py / self.pixel - win0[:, 1, None, None]) / max(H - 1, 1) * 2 - 1
        shape = px.shape
        grid = torch.stack([gx.reshape(K, -1), gy.reshape(K, -1)], -1)[:, :, None]  # [K, Q, 1, 2]
        out = F.grid_sample(img[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        out = out.reshape(shape)
        qx, qy = px / self.pixel, py / self.pixel
        inside = (qx >= 1) & (qx <= self.image_size[0]) & (qy >= 1) & (qy <= self.image_size[1])
        return out * inside

    def _authors_sources(self, idx_b):
        """Pixel positions [K, S, 2], intensities [K, S] and guards [S] of the authors' field sources."""
        e = self.env
        dev = e.device
        t = (e.step_count[idx_b] + 1).to(torch.float32)  # the authors' 1-based step counter
        obs_p = (e.obs_pos[idx_b] + e.obs_vel[idx_b] * e.dt) / self.pixel  # where the intruders will be
        obs_i = 10.0 * torch.clamp(e.obs_vel[idx_b].norm(dim=-1) * e.dt, min=self.swarm_speed) * t[:, None]
        # the virtual swarm centre: 2 · formation radius ahead of the formation's centre
        start = e.start_pos[idx_b]
        mid = start.mean(1)
        target_mid = e.waypoints[idx_b][:, :, -1].mean(1)
        to_dest = target_mid - mid
        length = to_dest.norm(dim=-1).clamp_min(1e-6)
        direction = to_dest / length[:, None]
        offset = 2 * (start - mid[:, None]).norm(dim=-1).amax(1)
        c0 = torch.round((mid + offset[:, None] * direction) / self.pixel) * self.pixel
        T = int(t.max().item())
        k = torch.arange(T, device=dev, dtype=torch.float32)
        # the first move is one UAV step, the later ones centre_step (the authors' test: 5 m)
        later = self.step_length if self.centre_step is None else self.centre_step
        travel = torch.minimum(torch.where(k > 0, self.step_length + (k - 1) * later, 0.0)[None],
                               length[:, None])  # stops at the destination
        trail = c0[:, None] + travel[..., None] * direction[:, None]
        trail_i = torch.where(k[None] < t[:, None], 10.0 * self.swarm_speed, 0.0)
        pos = torch.round(torch.cat([obs_p, trail / self.pixel], 1))
        inten = torch.cat([obs_i, trail_i], 1)
        guard = torch.cat([torch.full((e.n_obstacles,), self.guard, device=dev),
                           torch.full((T,), self.swarm_guard, device=dev)]) / self.pixel
        return pos, inten, guard

    def _authors_window(self, p0, idx_b):
        """Field (frozen over the step), the UAV's potential and the edge image in a window around each UAV."""
        e = self.env
        dev = e.device
        pos, inten, guard = self._authors_sources(idx_b)  # pixels
        a = 10.0 * self.alpha
        W_img, H_img = self.image_size
        # the image maximum of each source's weight: at its own pixel, or at the image's nearest pixel
        near_x = pos[..., 0].clamp(1, W_img) - pos[..., 0]
        near_y = pos[..., 1].clamp(1, H_img) - pos[..., 1]
        d_img = torch.sqrt(near_x * near_x + near_y * near_y)
        peak = (torch.maximum(d_img, guard) + a) ** 2  # 1 / max weight
        q = torch.round(p0 / self.pixel)  # [K, 2]
        R = math.ceil(self.step_length / self.pixel) + 2 + self._k_r
        off = torch.arange(-R, R + 1, device=dev, dtype=torch.float32)
        gx = q[:, 0, None] + off  # [K, S]
        gy = q[:, 1, None] + off
        dx = gx[:, None, None, :] - pos[..., 0, None, None]  # [K, Src, 1, S]
        dy = gy[:, None, :, None] - pos[..., 1, None, None]  # [K, Src, S, 1]
        d = torch.sqrt(dx * dx + dy * dy)
        w = (torch.maximum(d, guard[None, :, None, None]) + a) ** -2 * (peak * inten)[..., None, None]
        field = w.sum(1)  # [K, S(y), S(x)]
        win0 = torch.stack([gx[:, 0], gy[:, 0]], -1)
        U0 = self._sample_window(field, p0[:, 0, None, None], p0[:, 1, None, None], win0).reshape(-1)
        mask = (field > U0[:, None, None]).to(torch.float32)[:, None]
        kd, ks, r = self._k_d, self._k_s, self._k_r
        ix = F.conv2d(F.conv2d(mask, kd.view(1, 1, 1, -1)), ks.view(1, 1, -1, 1))
        iy = F.conv2d(F.conv2d(mask, ks.view(1, 1, 1, -1)), kd.view(1, 1, -1, 1))
        eext = torch.sqrt(ix * ix + iy * iy)[:, 0]  # valid part: pixels r … S−1−r
        return eext, win0 + r, U0

    # ------------------------------------------------------------------ cost
    def _cost(self, u, ctx):
        """Cost [K, P] of particles ``u`` [K, P, 2] in [-1, 1]."""
        px, py = self._points(u, ctx)
        first = ctx["first"]
        ddx = px[:, :, 2:] - 2 * px[:, :, 1:-1] + px[:, :, :-2]
        ddy = py[:, :, 2:] - 2 * py[:, :, 1:-1] + py[:, :, :-2]
        e_curv = torch.sqrt(ddx * ddx + ddy * ddy).sum(-1) / self.pixel
        if self.steps.arc == "authors":
            e_ext = self._eext(px, py, ctx)
        else:  # the project's relative arc: external energy on the candidate points only
            e_ext = self._eext(px[:, :, first:], py[:, :, first:], ctx)
        cost = 0.5 * e_curv - 0.5 * e_ext.sum(-1)
        if self.steps.cost == "penalised" and self.collision_weight > 0:
            _, _, penalty = self._field_members(px[:, :, first:], py[:, :, first:], ctx, ctx["t"], True)
            cost = cost + self.collision_weight * penalty.sum(-1)
        return cost

    def _member_context(self, ctx, idx_b, idx_i):
        """Sources of the ``members`` field and of the safety penalty: obstacles then swarm members."""
        e = self.env
        n, dev = e.n_uavs, e.device
        active = ~e.arrived
        p0 = ctx["p0"]
        v_all = unit(e.uav_heading) * e.uav_speed * active.unsqueeze(-1)  # [B, n, 2]
        v_self = v_all[idx_b, idx_i]
        obs_p, obs_v = e.obs_pos[idx_b], e.obs_vel[idx_b]
        mem_p, mem_v = e.uav_pos[idx_b], v_all[idx_b]
        src_pos = torch.cat([obs_p, mem_p], 1)
        src_vel = torch.cat([obs_v, mem_v], 1)
        scale_o = 10.0 * obs_v.norm(dim=-1)
        scale_m = 10.0 * (mem_v - v_self[:, None]).norm(dim=-1)
        d0 = (src_pos - p0[:, None]).norm(dim=-1)
        is_self = torch.arange(n, device=dev)[None] == idx_i[:, None]
        member_ok = active[idx_b] & ~is_self
        ok = torch.cat([torch.ones_like(scale_o, dtype=torch.bool), member_ok], 1) & (d0 <= e.sensing_range)
        src_scale = torch.cat([scale_o, scale_m], 1) * ok
        d_safe = (torch.cat([torch.full_like(scale_o, e.d_obs), torch.full_like(scale_m, e.d_v2v)], 1)
                  + self.safety_margin)
        ctx.update(
            src_x=src_pos[..., 0].T.contiguous(), src_y=src_pos[..., 1].T.contiguous(),
            src_vx=src_vel[..., 0].T.contiguous(), src_vy=src_vel[..., 1].T.contiguous(),
            src_scale=src_scale.T.contiguous(),
            # masked sources never count in the safety penalty
            src_inv_safe=torch.where(ok, 1.0 / d_safe, torch.full_like(d_safe, 1e9)).T.contiguous(),
        )
        U0, _, _ = self._field_members(p0[:, 0, None, None], p0[:, 1, None, None], ctx, torch.zeros(1, device=dev))
        ctx["U0"] = U0.reshape(-1)

    def _context(self, idx_b, idx_i):
        """Everything the cost needs for the K avoiding UAVs ``(idx_b, idx_i)``."""
        e = self.env
        dev = e.device
        p0 = e.uav_pos[idx_b, idx_i]  # [K, 2]
        theta = e.uav_heading[idx_b, idx_i]
        L = self.step_length
        first_of_row = torch.searchsorted(idx_b, idx_b)  # idx_b is sorted: first index of each row
        rank = torch.arange(idx_b.numel(), device=dev) - first_of_row  # k-th avoiding UAV of its row
        ctx = dict(p0=p0, theta=theta, idx_b=idx_b, rank=rank)
        if self.steps.arc == "authors":
            # 100 samples per arc (linspace over [0, ΔS]); the cost reads the previous arc's
            # samples 1, 11, …, 91 and the candidate's 10, 20, …, 100
            j = torch.arange(1, PREV_SAMPLES + 1, device=dev, dtype=torch.float32)
            ctx["s"] = (10 * j - 1) / 99 * L
            s_prev = (10 * j - 10) / 99 * L
            kappa = self.prev_kappa[idx_b, idx_i]  # counter-clockwise
            omega_prev = theta - kappa * L / 2  # its chord is the heading flown
            ex, ey = self._arc_points(torch.zeros_like(theta), torch.zeros_like(theta), omega_prev[:, None],
                                      kappa[:, None], torch.cat([s_prev, s_prev.new_full((1,), L)]))
            ctx["prev_x"] = (p0[:, 0, None] + ex[:, 0, :-1] - ex[:, 0, -1:]).contiguous()
            ctx["prev_y"] = (p0[:, 1, None] + ey[:, 0, :-1] - ey[:, 0, -1:]).contiguous()
            ctx["first"] = PREV_SAMPLES
            ctx["times"] = torch.cat([s_prev - L, ctx["s"]]) / e.uav_speed
        else:
            N = self.n_points
            ctx["s"] = torch.arange(1, N + 1, device=dev, dtype=torch.float32) * (L / N)
            prev = p0 - unit(theta) * (L / N)
            ctx["prev_x"] = torch.stack([prev[:, 0], p0[:, 0]], -1)
            ctx["prev_y"] = torch.stack([prev[:, 1], p0[:, 1]], -1)
            ctx["first"] = 2
            ctx["times"] = ctx["s"] / e.uav_speed
        ctx["t"] = ctx["s"] / e.uav_speed
        if self.steps.field == "members" or self.steps.cost == "penalised":
            self._member_context(ctx, idx_b, idx_i)
        if self.steps.field == "authors":
            ctx["eext"], ctx["win0"], ctx["U0_image"] = self._authors_window(p0, idx_b)
        return ctx

    # ------------------------------------------------------------------ initial guess
    def _initial(self, ctx, u_pred: torch.Tensor, u_path: torch.Tensor) -> torch.Tensor:
        """Initial particles [K, P, 2] in [-1, 1]."""
        K, P, dev, gen = u_pred.shape[0], self.particles, u_pred.device, self.generator
        noise = torch.randn(K, P, 2, generator=gen, device=dev)
        if self.steps.init == "authors":
            unit_idx = 2.0 / (GRID - 1)  # one grid index in [-1, 1] coordinates
            # the authors' atand(y0 / x0), read for the k-th UAV of the swarm when the k-th
            # avoiding UAV is planned (their array is indexed by species, not by UAV)
            p0 = self.env.uav_pos[ctx["idx_b"], ctx["rank"]]
            atan_deg = torch.rad2deg(torch.atan(p0[:, 1] / p0[:, 0]))
            idx = torch.stack([torch.zeros_like(atan_deg), atan_deg], -1)[:, None] + noise  # grid indices
            return (-1.0 + (idx.clamp(1.0, GRID) - 1.0) * unit_idx).clamp(-1.0, 1.0)
        x = (u_pred[:, None] + self.init_spread * noise).clamp(-1, 1)
        x[:, 0] = u_pred
        x[:, 1] = u_path
        return x

    # ------------------------------------------------------------------ PSO
    def optimise(self, ctx, u_pred: torch.Tensor, u_path: torch.Tensor) -> torch.Tensor:
        """Best particle [K, 2] in [-1, 1] (see the module docstring for the PSO variants)."""
        x = self._initial(ctx, u_pred, u_path)
        if self.steps.pso == "constricted":
            return self._pso_constricted(ctx, x)
        return self._pso_authors(ctx, x, adaptive=self.steps.pso == "adaptive")

    def _pso_authors(self, ctx, x: torch.Tensor, adaptive: bool) -> torch.Tensor:
        K, P, dev, gen = x.shape[0], x.shape[1], x.device, self.generator
        unit_idx = 2.0 / (GRID - 1)
        c1, c2 = self.chi * self.phi1, self.chi * self.phi2
        v = torch.rand(K, P, 2, generator=gen, device=dev) * unit_idx
        pbest, pcost = x.clone(), torch.zeros(K, P, device=dev)  # personal bests start at cost 0, unevaluated
        rows = torch.arange(K, device=dev)
        gbest = pbest[:, 0].clone()
        attract = gbest
        w = 0.9
        for _ in range(self.iterations):
            r1 = torch.rand(K, P, 2, generator=gen, device=dev)
            r2 = torch.rand(K, P, 2, generator=gen, device=dev)
            v = w * v + c1 * r1 * (pbest - x) + c2 * r2 * (attract[:, None] - x)
            x = (x + v).clamp(-1.0, 1.0)
            cost = self._cost(x, ctx)
            better = cost < pcost
            pbest = torch.where(better[..., None], x, pbest)
            pcost = torch.where(better, cost, pcost)
            gbest = pbest[rows, pcost.argmin(1)]
            # the attractor of the next update: the global best moved by one Gaussian number × a tenth of the grid
            g = torch.randn((), generator=gen, device=dev)
            attract = (gbest + (GRID / 10) * unit_idx * g).clamp(-1.0, 1.0)
            if adaptive:
                w = self._adaptive_inertia(x, attract)
            else:
                w = 0.0  # the authors' code never applies its adaptive weight (see the module docstring)
        return gbest

    @staticmethod
    def _adaptive_inertia(x: torch.Tensor, attract: torch.Tensor) -> torch.Tensor:
        """``1 / (1 + 1.5 · 10^(−2.6 f))`` of the evolutionary factor ``f`` [K, 1, 1] of each swarm."""
        d_all = torch.cdist(x, x).mean(-1)  # mean distance of each particle to the others [K, P]
        dg = (x - attract[:, None]).norm(dim=-1).mean(-1)
        dmin, dmax = d_all.amin(-1), d_all.amax(-1)
        f = (dg - dmin) / (dmax - dmin).clamp_min(1e-12)  # not clamped to [0, 1], as in the authors' code
        return (1.0 / (1.0 + 1.5 * 10.0 ** (-2.6 * f)))[:, None, None]

    def _pso_constricted(self, ctx, x: torch.Tensor) -> torch.Tensor:
        K, P, dev, gen = x.shape[0], x.shape[1], x.device, self.generator
        v = torch.zeros_like(x)
        cost = self._cost(x, ctx)
        pbest, pcost = x.clone(), cost.clone()
        gi = pcost.argmin(1)
        rows = torch.arange(K, device=dev)
        gbest, gcost = pbest[rows, gi].clone(), pcost[rows, gi].clone()
        w0, w1 = self.inertia
        for it in range(self.iterations):
            w = w0 - (w0 - w1) * it / max(self.iterations - 1, 1)
            r1 = torch.rand(K, P, 2, generator=gen, device=dev)
            r2 = torch.rand(K, P, 2, generator=gen, device=dev)
            v = self.chi * (w * v + self.phi1 * r1 * (pbest - x) + self.phi2 * r2 * (gbest[:, None] - x))
            v = v.clamp(-1.0, 1.0)
            x = (x + v).clamp(-1.0, 1.0)
            jittered = (gbest + self.jitter * 2.0 * torch.randn(K, 2, generator=gen, device=dev)).clamp(-1.0, 1.0)
            both = self._cost(torch.cat([x, jittered[:, None]], 1), ctx)
            cost, cj = both[:, :P], both[:, P]
            better = cost < pcost
            pbest = torch.where(better[..., None], x, pbest)
            pcost = torch.where(better, cost, pcost)
            gi = pcost.argmin(1)
            cand, ccost = pbest[rows, gi], pcost[rows, gi]
            use_j = cj < ccost
            cand = torch.where(use_j[:, None], jittered, cand)
            ccost = torch.where(use_j, cj, ccost)
            improve = ccost < gcost
            gbest = torch.where(improve[:, None], cand, gbest)
            gcost = torch.where(improve, ccost, gcost)
        return gbest

    # ------------------------------------------------------------------ policy
    @torch.no_grad()
    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        e = self._require_env()
        if self.prev_kappa is None or self.prev_kappa.shape != (e.batch_size[0], e.n_uavs):
            self.bind(e)
        action = e.path_following_action().squeeze(-1).clone()  # [B, n]
        avoid = self.avoiding(done_rows(tensordict))
        self.last_avoiding = avoid
        idx_b, idx_i = avoid.nonzero(as_tuple=True)
        K = idx_b.numel()
        self.last_planned = K
        new_kappa = torch.zeros_like(self.prev_kappa)
        if K:
            ctx = self._context(idx_b, idx_i)
            theta = ctx["theta"]
            u_pred = self._to_box(theta, self.prev_kappa[idx_b, idx_i], theta)
            u_path = self._to_box(theta + action[idx_b, idx_i] * e.max_turn, torch.zeros(K, device=e.device), theta)
            best = self.optimise(ctx, u_pred, u_path)
            omega, kappa = self._omega_kappa(best[:, None], theta)
            omega, kappa = omega[:, 0], kappa[:, 0]
            turn = wrap_angle(omega + kappa * self.step_length / 2 - theta)
            action[idx_b, idx_i] = (turn / e.max_turn).clamp(-1.0, 1.0)
            new_kappa[idx_b, idx_i] = kappa
            self.last_arcs = (idx_b, idx_i, omega, kappa)
        else:
            self.last_arcs = None
        self.prev_kappa = new_kappa
        return action
