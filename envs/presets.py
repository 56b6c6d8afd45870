"""Hand-built scenarios set through the environment's state setters.

``e2coop_authors_*`` rebuilds the test of the E2Coop authors' own MATLAB code
(``runmeE2Coop.m`` of github.com/sunningshore/E2Coop, read for its geometry only), so the
planner can be compared with the numbers of that code on the same geometry:

- 3 UAVs on a circle of radius 20 m around (95, 95), at the angles −180°, −60° and 60°
  (``linspace(-π, π, n + 1)`` without the last point), all heading 45° — toward the
  swarm's destination (250, 250);
- the swarm's virtual centre sits ``2 · radius`` ahead of the circle's centre toward the
  destination (the authors' offset); each UAV's target is its formation slot when that
  centre has reached the destination;
- one intruder starting at (180, 180), heading −135° (straight at the swarm) at
  ``speed`` metres per step, ``speed`` = 0 … 10 in the authors' sweep;
- the UAVs' step length is ``max(speed, 5)`` metres (the authors' arc length per step) unless
  ``uav_speed`` is given (the CoDe task flies 10 m/s).

Only the state is replaced after a normal reset, so everything else (collision checks,
metrics, path following) is the environment's own.

The authors' episode also ends differently from the task's: a UAV that has passed the
intruder flies to its formation slot (the virtual centre plus its initial offset), the
centre stops once every UAV has passed, and the run ends when the formation is restored
(every UAV within 5 m of its slot). :class:`E2CoopAuthorsEpisode` applies that rule
through the same setters (each passed UAV's target becomes its slot, with a 5 m target
radius); ``formation=False`` keeps the task's rule (fly on to the slot at the
destination, the env's target radius). ``steps="env"`` flies every UAV at the env's one speed
(the UAVs keep their speed where the authors' slow to 5 m per step). ``steps="authors"``
gives each UAV the authors' step through the env's ``uav_speed_scale``: ``max(speed, 5)``
while it avoids (the intruder within ``50 + 10 + speed`` and not yet passed), 5 m per step
otherwise, and none while it is within 5 m of its slot (their "in formation": their UAVs
hold in the first step at ``speed <= 5``, where the slot is exactly 5 m ahead); the centre
then moves as theirs does (``max(speed, 5)`` in the first step, 5 m after it). One
difference remains: a UAV that comes within 5 m of its still-moving slot hovers there (the
env's arrival is final) where the authors' waits and follows it again.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from .swarm import SwarmAvoidanceEnv

E2COOP_AUTHORS = {
    "circle_centre": (95.0, 95.0),
    "radius": 20.0,
    "n_uavs": 3,
    "destination": (250.0, 250.0),
    "intruder_start": (180.0, 180.0),
    "intruder_heading_deg": -135.0,
    "speeds": tuple(range(11)),
    "guard": 10.0,  # guardDist: the avoidance starts within 50 + guard + speed of the intruder
    "formation_step": 5.0,  # step of the UAVs that do not avoid, and of the virtual centre after the first step
    "formation_radius": 5.0,  # "in formation": within this of the slot
}
STEP_RULES = ("env", "authors")


def _check_speed(speed: float) -> float:
    if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not math.isfinite(speed) or speed < 0:
        raise ValueError(f"e2coop_authors: speed={speed!r} is invalid; allowed: a finite number >= 0 (metres per step)")
    return float(speed)


def e2coop_authors_geometry(speed: float) -> dict[str, torch.Tensor]:
    """Start positions ``[n, 2]``, heading ``[n]``, targets ``[n, 2]``, intruder position and velocity ``[1, 2]``."""
    speed = _check_speed(speed)
    g = E2COOP_AUTHORS
    n, r = g["n_uavs"], g["radius"]
    centre = torch.tensor(g["circle_centre"])
    dest = torch.tensor(g["destination"])
    angles = torch.linspace(-math.pi, math.pi, n + 1, dtype=torch.float64)[:-1].float()
    pos = centre + r * torch.stack([angles.cos(), angles.sin()], -1)
    direction = (dest - centre) / (dest - centre).norm()
    offset = 2 * max(float((pos - centre).norm(dim=-1).max()), r)
    swarm_centre = centre + offset * direction  # the authors' virtual swarm centre
    targets = pos - swarm_centre + dest  # formation slots with the virtual centre at the destination
    heading = torch.full((n,), math.atan2(float(direction[1]), float(direction[0])))
    h = math.radians(g["intruder_heading_deg"])
    obs_pos = torch.tensor([g["intruder_start"]])
    obs_vel = speed * torch.tensor([[math.cos(h), math.sin(h)]])
    return {"uav_pos": pos, "uav_heading": heading, "targets": targets, "obs_pos": obs_pos, "obs_vel": obs_vel}


def e2coop_authors_env(speed: float, *, uav_speed: float | None = None, batch_size: int = 1,
                       max_steps: int = 80, seed: int | None = 0, **env_kwargs) -> SwarmAvoidanceEnv:
    """The environment of the authors' test (3 UAVs, 1 intruder, 300 m × 300 m, one waypoint = the target).

    ``uav_speed=None`` uses the authors' step length ``max(speed, 5)`` with ``dt = 1``.
    Call :func:`e2coop_authors_reset` (not ``env.reset``) to start an episode.
    """
    speed = _check_speed(speed)
    if uav_speed is None:
        uav_speed = max(speed, 5.0)
    kwargs = dict(batch_size=batch_size, arena_width=300.0, arena_length=300.0, dt=1.0, max_steps=max_steps,
                  uav_speed=float(uav_speed), obstacle_speed=speed, n_waypoints=1, seed=seed)
    kwargs.update(env_kwargs)
    return SwarmAvoidanceEnv(E2COOP_AUTHORS["n_uavs"], 1, **kwargs)


def _authors_reset(env: SwarmAvoidanceEnv, speed: float) -> TensorDictBase:
    """Reset ``env`` and overwrite every row with the authors' scenario; returns the tensordict to step from.

    The intruder's velocity is ``speed`` m per step along −135° whatever the env's
    ``obstacle_speed``; the spawn distances in the env's running metrics are recomputed
    for the new state.
    """
    g = e2coop_authors_geometry(speed)
    if env.n_uavs != E2COOP_AUTHORS["n_uavs"] or env.n_obstacles != 1 or env.n_waypoints != 1:
        raise ValueError(f"e2coop_authors_reset: the env has n_uavs={env.n_uavs}, n_obstacles={env.n_obstacles}, "
                         f"n_waypoints={env.n_waypoints}; allowed: 3, 1, 1 (build it with e2coop_authors_env)")
    env.reset()
    dev = env.device
    env.uav_pos = g["uav_pos"].to(dev)
    env.start_pos = g["uav_pos"].to(dev)
    env.uav_heading = g["uav_heading"].to(dev)
    env.waypoints = g["targets"][:, None].to(dev)
    env.obs_pos = g["obs_pos"].to(dev)
    env.obs_vel = (g["obs_vel"] / env.dt).to(dev)
    env.wp_index = torch.zeros(env.n_uavs, dtype=torch.long)
    env.arrived = torch.zeros(env.n_uavs, dtype=torch.bool)
    B = env.batch_size[0]
    pos = env.uav_pos
    d_uu = (pos[:, :, None] - pos[:, None]).norm(dim=-1) + torch.eye(env.n_uavs, device=dev) * 1e9
    env._metric["min_dist_u2u"] = d_uu.flatten(1).amin(1)
    env._metric["min_dist_u2o"] = (pos - env.obs_pos).norm(dim=-1).amin(1)
    td = env.observe()
    false = torch.zeros(B, 1, dtype=torch.bool, device=dev)
    td.set("done", false)
    td.set("terminated", false.clone())
    td.set("truncated", false.clone())
    return td


class E2CoopAuthorsEpisode:
    """One run of the authors' test: reset, then :meth:`before_step` before every policy call.

    ``formation=True`` (the authors' rule): while any UAV still has the intruder ahead, the
    virtual centre moves ``uav_speed · dt`` per step toward the destination; a UAV that
    has passed the intruder targets its slot (centre + its initial offset from it;
    ``moving_slots=False``: only once all have passed), and once all have passed the
    centre stops. ``centre_step`` (m): the centre's move per step after the first one
    (``None``: ``uav_speed · dt`` throughout). The authors' centre moves ``max(v, 5)`` in the
    first step and 5 m after it, because their script sets every non-avoiding UAV's step
    length to 5 in the first step and the centre moves at the UAVs' mean step length.
    ``steps``: ``"env"`` (every UAV flies ``uav_speed · dt``) or ``"authors"`` (each UAV's
    step as the authors' script sets it, see the module docstring; needs ``formation``;
    ``centre_step`` then defaults to their 5 m).
    :meth:`make` builds the env with the authors' 5 m "formation restored" radius as its
    target radius.
    """

    def __init__(self, env: SwarmAvoidanceEnv, speed: float, *, formation: bool = True, moving_slots: bool = True,
                 centre_step: float | None = None, steps: str = "env") -> None:
        self.env, self.speed, self.formation = env, _check_speed(speed), bool(formation)
        self.moving_slots = bool(moving_slots)
        if centre_step is not None and not (math.isfinite(centre_step) and centre_step >= 0):
            raise ValueError(f"E2CoopAuthorsEpisode: centre_step={centre_step!r} is invalid; "
                             "allowed: None or a number >= 0")
        if steps not in STEP_RULES:
            raise ValueError(f"E2CoopAuthorsEpisode: steps={steps!r} is invalid; allowed: {' | '.join(STEP_RULES)}")
        if steps == "authors" and not self.formation:
            raise ValueError("E2CoopAuthorsEpisode: steps='authors' needs formation=True "
                             "(the steps depend on the slots)")
        self.steps = steps
        if steps == "authors" and centre_step is None:
            centre_step = E2COOP_AUTHORS["formation_step"]
        self.centre_step = None if centre_step is None else float(centre_step)

    @classmethod
    def make(cls, speed: float, *, formation: bool = True, moving_slots: bool = True, uav_speed: float | None = None,
             centre_step: float | None = None, steps: str = "env", **env_kwargs) -> "E2CoopAuthorsEpisode":
        """The env (5 m target radius with ``formation``) and its episode driver."""
        if formation:
            env_kwargs.setdefault("target_radius", E2COOP_AUTHORS["formation_radius"])
        return cls(e2coop_authors_env(speed, uav_speed=uav_speed, **env_kwargs), speed, formation=formation,
                   moving_slots=moving_slots, centre_step=centre_step, steps=steps)

    def reset(self) -> TensorDictBase:
        td = _authors_reset(self.env, self.speed)
        g = e2coop_authors_geometry(self.speed)
        dest = torch.tensor(E2COOP_AUTHORS["destination"])
        self.targets = g["targets"].to(self.env.device)
        self.offsets = self.targets - dest.to(self.env.device)  # slot = centre + offset
        self.dest = dest.to(self.env.device)
        self.centre = (dest - (g["targets"] - g["uav_pos"]).mean(0)).to(self.env.device).expand(
            self.env.batch_size[0], 2).clone()
        self.direction = (self.dest - self.centre[0]) / (self.dest - self.centre[0]).norm()
        self.stopped = torch.zeros(self.env.batch_size[0], dtype=torch.bool, device=self.env.device)
        self.calls = 0
        return td

    def passed(self) -> torch.Tensor:
        """``[B, n]`` bool: the intruder is behind the UAV (negative projection on its mission direction)."""
        e = self.env
        mission = self.targets - e.start_pos
        rel = e.obs_pos[:, None] - e.uav_pos[:, :, None]  # [B, n, m, 2]
        return ((rel * mission[:, :, None]).sum(-1) < 0).all(-1)

    def before_step(self) -> None:
        """Move the virtual centre; once every UAV has passed the intruder, send the UAVs to their slots."""
        if not self.formation:
            return
        e = self.env
        passed = self.passed()
        self.stopped |= passed.all(-1)
        moving = ~self.stopped
        step = e.uav_speed * e.dt
        if self.centre_step is not None and self.calls > 0:
            step = self.centre_step
        self.calls += 1
        left = (self.dest - self.centre).norm(dim=-1).clamp_max(step)
        self.centre = torch.where(moving[:, None], self.centre + left[:, None] * self.direction, self.centre)
        back = passed | self.stopped[:, None]
        if self.moving_slots:
            back = back & ~e.arrived
        else:
            back = self.stopped[:, None].expand_as(passed)
        if bool(back.any()):
            wp = e.waypoints.clone()
            slots = self.centre[:, None] + self.offsets
            wp[:, :, -1] = torch.where(back[..., None], slots, wp[:, :, -1])
            e.waypoints = wp
        if self.steps == "authors":
            e.uav_speed_scale = self._authors_steps(passed) / (e.uav_speed * e.dt)

    def _authors_steps(self, passed: torch.Tensor) -> torch.Tensor:
        """``[B, n]`` step length of each UAV in this step, as the authors' script sets it."""
        e, g = self.env, E2COOP_AUTHORS
        d = (e.obs_pos[:, None] - e.uav_pos[:, :, None]).norm(dim=-1).amin(-1)  # [B, n]
        avoiding = (d <= 50.0 + g["guard"] + self.speed) & ~passed & ~self.stopped[:, None]
        slots = self.centre[:, None] + self.offsets
        # their "<= 5" holds exactly for a slot 5 m ahead in double precision; float32 positions need a millimetre
        holding = (slots - e.uav_pos).norm(dim=-1) <= g["formation_radius"] + 1e-3
        step = torch.where(avoiding, e.uav_speed * e.dt, g["formation_step"])
        return torch.where(~avoiding & holding, 0.0, step)


def e2coop_authors_reset(env: SwarmAvoidanceEnv, speed: float) -> TensorDictBase:
    """Reset ``env`` and overwrite every row with the authors' scenario (the task's episode rule)."""
    return _authors_reset(env, speed)
