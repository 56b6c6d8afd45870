"""What the environment accepts and returns: its arguments' allowed values and its TorchRL specs.

A bad argument fails in one line that names it and what is allowed, before anything is
allocated; the specs describe the tensordicts that the kernels build without per-leaf
validation (their shapes are right by construction).
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from .rules import LEAVE_ARENA, REWARD_DIRECTIONS, REWARD_MODES, TIMEOUTS

METRIC_KEYS = ("min_dist_u2o", "min_dist_u2u", "collision", "success", "path_length", "energy", "episode_reward",
               "steps")

_POSITIVE = ("arena_width", "arena_length", "dt", "uav_speed", "sensing_range", "d_obs", "d_v2v", "target_radius",
             "formation_spacing")
_FINITE = ("r_collide", "r_target", "r_exit")
BACKENDS = ("torch", "native")  # the batched tensor kernel, or the compiled one (envs/native.py)


def _require(ok: bool, name: str, value, allowed: str) -> None:
    if not ok:
        raise ValueError(f"SwarmAvoidanceEnv: {name}={value!r} is invalid; allowed: {allowed}")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_arguments(args: Mapping[str, Any]) -> int:
    """Check ``SwarmAvoidanceEnv``'s constructor arguments ``args`` (by name); returns the batch size."""
    batch_size = args["batch_size"]
    if _is_int(batch_size):
        batch_size = (batch_size,)
    _require(isinstance(batch_size, (tuple, list, torch.Size)) and len(batch_size) == 1
             and _is_int(int(batch_size[0])) and int(batch_size[0]) >= 1,
             "batch_size", batch_size, "a single positive integer")
    _require(_is_int(args["n_uavs"]) and args["n_uavs"] >= 1, "n_uavs", args["n_uavs"], "an integer >= 1")
    _require(_is_int(args["n_obstacles"]) and args["n_obstacles"] >= 0, "n_obstacles", args["n_obstacles"],
             "an integer >= 0")
    for name in _POSITIVE:
        _require(_is_number(args[name]) and args[name] > 0, name, args[name], "a finite number > 0")
    _require(_is_number(args["obstacle_speed"]) and args["obstacle_speed"] >= 0, "obstacle_speed",
             args["obstacle_speed"], "a finite number >= 0")
    _require(_is_int(args["max_steps"]) and args["max_steps"] >= 1, "max_steps", args["max_steps"], "an integer >= 1")
    fov, turn = args["fov_deg"], args["max_turn_deg"]
    _require(_is_number(fov) and 0 < fov <= 360, "fov_deg", fov, "a number in (0, 360]")
    _require(_is_number(turn) and 0 < turn <= 180, "max_turn_deg", turn, "a number in (0, 180]")
    for name, allowed in (("reward", tuple(REWARD_MODES)), ("reward_direction", REWARD_DIRECTIONS),
                          ("leave_arena", LEAVE_ARENA), ("timeout", TIMEOUTS)):
        _require(args[name] in allowed, name, args[name], " | ".join(allowed))
    _require(isinstance(args["absorbing_success"], bool), "absorbing_success", args["absorbing_success"],
             "true | false")
    _require(_is_number(args["r_energy"]) and args["r_energy"] >= 0, "r_energy", args["r_energy"],
             "a finite number >= 0")
    _require(isinstance(args["observe_time"], bool), "observe_time", args["observe_time"], "true | false")
    for name in _FINITE:
        _require(_is_number(args[name]), name, args[name], "a finite number")
    _require(_is_int(args["n_waypoints"]) and args["n_waypoints"] >= 1, "n_waypoints", args["n_waypoints"],
             "an integer >= 1")
    for name in ("path_jitter", "aim_jitter"):
        _require(_is_number(args[name]) and args[name] >= 0, name, args[name], "a finite number >= 0")
    cone, meet = args["approach_cone_deg"], args["meet_time"]
    _require(_is_number(cone) and 0 <= cone <= 180, "approach_cone_deg", cone, "a number in [0, 180]")
    _require(isinstance(meet, (tuple, list)) and len(meet) == 2 and all(_is_number(t) for t in meet)
             and 0 < meet[0] <= meet[1], "meet_time", meet, "(low, high) with 0 < low <= high")
    _require(args["backend"] in BACKENDS, "backend", args["backend"], " | ".join(BACKENDS))
    device = args["device"]
    if args["backend"] == "native" and device is not None and torch.device(device).type != "cpu":
        raise ValueError(f"SwarmAvoidanceEnv: backend='native' runs on the CPU; device={str(device)!r} is not "
                         "allowed with it (use backend='torch' on other devices)")
    return int(batch_size[0])


def make_specs(B: int, n: int, m: int, state_dim: int, device: torch.device) -> dict[str, Composite]:
    """The observation, action, reward and done specs of ``B`` environments of ``n`` UAVs and ``m`` obstacles."""
    V, dev = n + m, device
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
    flag = dict(n=2, shape=(B, 1), dtype=torch.bool, device=dev)
    return {
        "observation_spec": Composite(agents=agents_obs, state=Unbounded((B, state_dim), device=dev), metrics=metrics,
                                      shape=(B,), device=dev),
        "action_spec": Composite(
            agents=Composite(action=Bounded(-1.0, 1.0, (B, n, 1), device=dev), shape=(B, n), device=dev),
            shape=(B,), device=dev),
        "reward_spec": Composite(
            agents=Composite(reward=Unbounded((B, n, 1), device=dev), shape=(B, n), device=dev),
            shape=(B,), device=dev),
        "done_spec": Composite(done=Categorical(**flag), terminated=Categorical(**flag), truncated=Categorical(**flag),
                               shape=(B,), device=dev),
    }


def zero_metrics(B: int, n: int, no_pair: float, device: torch.device) -> dict[str, torch.Tensor]:
    """The running metrics of ``B`` episodes that have not started (distances: ``no_pair``)."""
    return {
        "min_dist_u2o": torch.full((B,), no_pair, device=device),
        "min_dist_u2u": torch.full((B,), no_pair, device=device),
        "collision": torch.zeros(B, dtype=torch.bool, device=device),
        "success": torch.zeros(B, dtype=torch.bool, device=device),
        "path_length": torch.zeros(B, n, device=device), "energy": torch.zeros(B, n, device=device),
        "episode_reward": torch.zeros(B, device=device),
        "steps": torch.zeros(B, dtype=torch.long, device=device),
    }
