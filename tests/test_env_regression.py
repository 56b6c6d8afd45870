"""The environment's two step kernels against the task's rules (``envs/rules.py``).

``SwarmAvoidanceEnv`` runs the rules through a batched kernel (``envs/kernel.py``, batch-last
workspace, every swept distance in one gather), at B = 1 on the CPU a kernel in plain
Python floats (``envs/_scalar.py``), and with ``backend="native"`` a compiled one
(``envs/native_kernel.cpp``). ``TaskRules.step`` is the same task written for reading,
batch first. Here both kernels start from random states (put in with ``env.set_state``)
and from seeded resets, get the same actions as the rules, and every output must agree
to float32 rounding: one step from many random states (every registered reward mode,
the objective's options), and whole episodes with UAVs turning, passing waypoints,
arriving, colliding, leaving the arena and the sensor's view.
"""
from __future__ import annotations

import math

import pytest
import torch

from code_torchrl.envs import REWARD_MODES, SwarmAvoidanceEnv, SwarmState, TaskRules
from code_torchrl.envs.rules import StepResult

ATOL = 1e-5  # normalised observations, rewards
ATOL_M = 1e-3  # metres (positions up to 300 m in float32)


def assert_step_matches(nxt, want: StepResult, metrics: dict[str, torch.Tensor]) -> None:
    """The env's ``"next"`` tensordict against the rules' step result and running metrics."""
    B, n = want.individual_reward.shape
    torch.testing.assert_close(nxt["agents", "observation"], want.seen.observation, atol=ATOL, rtol=0)
    assert torch.equal(nxt["agents", "visible"], want.seen.visible)
    torch.testing.assert_close(nxt["state"], want.seen.state, atol=ATOL, rtol=0)
    torch.testing.assert_close(nxt["agents", "individual_reward"].squeeze(-1), want.individual_reward,
                               atol=ATOL, rtol=0)
    torch.testing.assert_close(nxt["agents", "reward"], want.team_reward[:, None, None].expand(B, n, 1),
                               atol=ATOL, rtol=0)
    assert torch.equal(nxt["terminated"].squeeze(-1), want.terminated)
    assert torch.equal(nxt["truncated"].squeeze(-1), want.truncated)
    assert torch.equal(nxt["done"].squeeze(-1), want.terminated | want.truncated)
    met = nxt["metrics"]
    for key in ("collision", "success", "steps"):
        assert torch.equal(met[key], metrics[key]), key
    for key in ("min_dist_u2o", "min_dist_u2u", "path_length"):
        torch.testing.assert_close(met[key], metrics[key], atol=ATOL_M, rtol=0, msg=key)
    torch.testing.assert_close(met["energy"], metrics["energy"], atol=ATOL, rtol=0)
    torch.testing.assert_close(met["episode_reward"], metrics["episode_reward"], atol=1e-4, rtol=0)


def step_both(env: SwarmAvoidanceEnv, td, state: SwarmState, metrics: dict, action: torch.Tensor):
    """Step the env and the rules with ``action`` [B, n, 1]; check that they agree; the rules' new
    state, step result and metrics."""
    td["agents", "action"] = action
    nxt = env.step(td)["next"]
    after, want = env.rules.step(state, action.squeeze(-1))
    metrics = TaskRules.add_up(metrics, want)
    assert_step_matches(nxt, want, metrics)
    assert_state_matches(env, after)
    return after, want, metrics


def assert_state_matches(env: SwarmAvoidanceEnv, want: SwarmState) -> None:
    got = env.get_state()
    torch.testing.assert_close(got.uav_pos, want.uav_pos, atol=ATOL_M, rtol=0)
    torch.testing.assert_close(got.obs_pos, want.obs_pos, atol=ATOL_M, rtol=0)
    torch.testing.assert_close(torch.cos(got.uav_heading - want.uav_heading), torch.ones_like(got.uav_heading),
                               atol=ATOL, rtol=0)
    assert torch.equal(got.arrived, want.arrived) and torch.equal(got.wp_index, want.wp_index)
    assert torch.equal(got.steps, want.steps)


# ----------------------------------------------------------------------------- random states
def random_state(rules: TaskRules, n: int, m: int, W: int, B: int, g: torch.Generator) -> SwarmState:
    """States no seeded reset makes: objects crowded into a 100 m square (collisions, sensing), some near
    the arena's edge, waypoints within 40 m (passing, arriving), from none to all UAVs arrived, any step."""
    def uniform(shape, low, high):
        return low + (high - low) * torch.rand(shape, generator=g)

    width, length = rules.arena
    corner = torch.stack([uniform((B, 1), -10.0, width - 90.0), uniform((B, 1), -10.0, length - 90.0)], -1)
    uav_pos = corner + uniform((B, n, 2), 0.0, 100.0)
    waypoints = uav_pos.unsqueeze(2) + uniform((B, n, W, 2), -40.0, 40.0)
    arrived = torch.rand(B, n, generator=g) < torch.rand(B, 1, generator=g)  # from none to all
    wp_index = torch.where(arrived, W - 1, torch.randint(0, W, (B, n), generator=g))
    speed = uniform((B, m, 1), 0.0, 8.0)
    return SwarmState(
        uav_pos=uav_pos, uav_heading=uniform((B, n), -math.pi, math.pi),
        start_pos=uav_pos + uniform((B, n, 2), -30.0, 30.0), waypoints=waypoints, wp_index=wp_index,
        arrived=arrived, obs_pos=corner + uniform((B, m, 2), 0.0, 100.0),
        obs_vel=speed * torch.nn.functional.normalize(uniform((B, m, 2), -1.0, 1.0), dim=-1),
        steps=torch.randint(0, rules.max_steps, (B,), generator=g),
    )


def take(state: SwarmState, rows) -> SwarmState:
    return SwarmState(**{key: value[rows] for key, value in vars(state).items()})


RANDOM_CASES = [
    # n, m, env options
    (1, 0, {}),
    (2, 1, {}),
    (3, 2, {"reward_direction": "original", "fov_deg": 120.0, "sensing_range": 60.0}),
    (3, 2, {"timeout": "terminate", "leave_arena": "terminate", "absorbing_success": True, "r_energy": 0.5,
            "observe_time": True, "r_exit": -7.0, "max_steps": 20}),
    (5, 3, {"fov_deg": 360.0, "n_waypoints": 1, "r_exit": -3.0}),
]


@pytest.mark.parametrize("reward", sorted(REWARD_MODES))
@pytest.mark.parametrize("n,m,options", RANDOM_CASES)
@pytest.mark.parametrize("backend", ["batched", "scalar", "native"])
def test_kernels_follow_the_rules_from_random_states(backend, n, m, options, reward, request):
    B, steps = 64, 3
    if backend == "native" and reward not in ("ave", "min"):
        pytest.skip("registered reward modes run on the tensor backend only")
    if backend == "native":
        request.getfixturevalue("native_toolchain")
    env = SwarmAvoidanceEnv(n, m, batch_size=1 if backend == "scalar" else B, reward=reward, seed=0,
                            backend="native" if backend == "native" else "torch", **options)
    assert env.use_scalar_step == (backend == "scalar")
    W = env.n_waypoints
    g = torch.Generator().manual_seed(n * 10 + m)
    start = random_state(env.rules, n, m, W, B, g)
    events = torch.zeros(5, dtype=torch.long)  # collisions, arrivals, waypoint advances, episode ends, successes
    for rows in [slice(b, b + 1) for b in range(0, B, 4)] if backend == "scalar" else [slice(None)]:
        state = take(start, rows)
        env.reset()
        env.set_state(state)
        assert_state_matches(env, state)
        metrics = env.metric
        td = env.observe()
        for _ in range(steps):
            action = torch.rand(*state.uav_heading.shape, 1, generator=g) * 2.4 - 1.2  # some outside [-1, 1]
            after, want, metrics = step_both(env, td, state, metrics, action)
            events += torch.stack([want.collision.sum(), (after.arrived & ~state.arrived).sum(),
                                   (after.wp_index > state.wp_index).sum(), (want.terminated | want.truncated).sum(),
                                   want.success.sum()])
            state, td = after, env.step_mdp(td)
    # the states exercised the rules: collisions (where there is a pair), arrivals, passed waypoints, ends, successes
    assert (events[0] > 0) == (n + m > 1) and (events[2] > 0) == (W > 1) and bool((events[[1, 3, 4]] > 0).all()), events


# ----------------------------------------------------------------------------- whole episodes
EPISODE_CASES = [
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
    # B = 1 runs the plain-Python kernel (envs/_scalar.py)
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


@pytest.mark.parametrize("backend", ["torch", "native"])
@pytest.mark.parametrize("n,m,kwargs,policy,B,T", EPISODE_CASES)
def test_kernels_follow_the_rules_over_an_episode(n, m, kwargs, policy, B, T, backend, request):
    """From a seeded reset the rules carry their own state: drift over the episode would show."""
    if backend == "native":
        request.getfixturevalue("native_toolchain")
    env = SwarmAvoidanceEnv(n, m, batch_size=B, seed=11, backend=backend, **kwargs)
    td = env.reset()
    state, metrics = env.get_state(), env.metric
    seen = env.rules.observe(state)
    torch.testing.assert_close(td["agents", "observation"], seen.observation, atol=ATOL, rtol=0)
    assert torch.equal(td["agents", "visible"], seen.visible)
    torch.testing.assert_close(td["state"], seen.state, atol=ATOL, rtol=0)
    g = torch.Generator().manual_seed(5)
    collided = exited = torch.zeros(B, dtype=torch.bool)
    for t in range(T):
        if policy == "follow" or (policy == "mixed" and t % 2 == 0):
            a = env.path_following_action()
        else:
            a = torch.rand(B, n, 1, generator=g) * 2.4 - 1.2  # some outside [-1, 1]: clamped
        state, want, metrics = step_both(env, td, state, metrics, a)
        collided, exited = collided | want.collision, exited | env.rules.left_arena(state)
        td = env.step_mdp(td)
    if policy == "follow" and m == 0:
        assert bool(state.arrived.all())  # the case exercised arrivals
    if policy == "random" and n > 1 and B > 1:
        assert bool(collided.any())  # ... and collisions
    if "r_exit" in kwargs:
        assert bool(exited.any())  # ... and exits, with their penalty


@pytest.mark.parametrize("seed", range(8))
def test_plain_python_step_matches_tensor_step(seed):
    """At B = 1 the env steps in plain Python floats; the batched kernel must agree with it, resets included."""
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
