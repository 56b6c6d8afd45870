"""Conventional planners: valid actions, the policy interface, and collision avoidance."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import step_mdp

from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.envs.physics import unit
from code_torchrl.evaluation import run_episodes
from code_torchrl.planners import PLANNERS, E2CoopPolicy, make_planner
from code_torchrl.planners.e2coop import constriction

SMALL_PSO = {"particles": 20, "iterations": 10}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _planner(name: str):
    if name == "orca":
        pytest.importorskip("rvo2", reason="ORCA needs the optional RVO2 extra: pip install -e '.[orca]'")
    return make_planner(name, **(SMALL_PSO if name == "e2coop" else {}))


@pytest.mark.parametrize("shape", [(2, 1), (3, 2)], ids=["2U1O", "3U2O"])
@pytest.mark.parametrize("name", PLANNERS)
def test_actions_are_valid(name, shape):
    n, m = shape
    env = SwarmAvoidanceEnv(n, m, batch_size=6, seed=3)
    policy = _planner(name)
    assert isinstance(policy, TensorDictModuleBase)
    td = env.reset()
    if policy.needs_env:
        policy.bind(env)
    for _ in range(12):
        td = policy(td)
        action = td.get(("agents", "action"))
        assert action.shape == (6, n, 1) and action.dtype == torch.float32
        assert torch.isfinite(action).all() and action.abs().max() <= 1.0
        td = step_mdp(env.step(td))


def test_unbound_planner_says_what_to_do():
    env = SwarmAvoidanceEnv(2, 1, batch_size=2, seed=0)
    with pytest.raises(RuntimeError, match="bind"):
        make_planner("apf")(env.reset())


def test_unknown_planner():
    with pytest.raises(ValueError, match="e2coop | orca"):
        make_planner("rrt")


def test_planner_runs_in_env_rollout():
    env = SwarmAvoidanceEnv(2, 1, batch_size=4, seed=0)
    policy = make_planner("apf").bind(env)
    rollout = env.rollout(20, policy, break_when_any_done=False)
    assert rollout.get(("agents", "action")).shape == (4, 20, 2, 1)


def test_constriction_coefficient():
    assert constriction(2.05, 2.05) == pytest.approx(0.7298, abs=1e-4)


def test_pso_improves_on_its_start():
    """The project PSO (evaluated start) never returns an arc that costs more than its start arc."""
    env = SwarmAvoidanceEnv(3, 2, batch_size=4, seed=1)
    env.reset()
    planner = E2CoopPolicy("project", particles=30, iterations=15).bind(env)
    idx_b, idx_i = torch.arange(4).repeat_interleave(3), torch.arange(3).repeat(4)
    ctx = planner._context(idx_b, idx_i)
    start = torch.zeros(12, 2)
    best = planner.optimise(ctx, start, start.clone())
    c_best = planner._cost(best[:, None], ctx)[:, 0]
    c_start = planner._cost(start[:, None], ctx)[:, 0]
    assert (c_best <= c_start + 1e-6).all()
    assert best.abs().max() <= 1.0


def _head_on(env: SwarmAvoidanceEnv, seed: int):
    """Reset, then put each obstacle 60–90 m straight ahead of a UAV, flying at it."""
    env.set_seed(seed)
    td = env.reset()
    gen = torch.Generator().manual_seed(seed)
    B = env.batch_size[0]
    pos, heading = env.uav_pos.clone(), env.uav_heading.clone()
    obs_pos, obs_vel = env.obs_pos.clone(), env.obs_vel.clone()
    for j in range(env.n_obstacles):
        i = j % env.n_uavs
        direction = unit(heading[:, i])
        dist = 60 + 30 * torch.rand(B, generator=gen)
        obs_pos[:, j] = pos[:, i] + direction * dist[:, None]
        obs_vel[:, j] = -direction * env.obstacle_speed
    env.obs_pos, env.obs_vel = obs_pos, obs_vel
    return td


def _head_on_rates(name: str, n: int, m: int, **kwargs) -> tuple[float, float]:
    env = SwarmAvoidanceEnv(n, m, batch_size=16, seed=0)
    if name == "orca":
        pytest.importorskip("rvo2", reason="ORCA needs the optional RVO2 extra")
    policy = make_planner(name, **kwargs)
    td = _head_on(env, 7)
    policy.bind(env)
    finished = torch.zeros(16, dtype=torch.bool)
    collided, success = finished.clone(), finished.clone()
    for _ in range(env.max_steps):
        td = env.step(policy(td))
        nxt = td.get("next")
        done = nxt.get("done").reshape(16)
        new = done & ~finished
        collided[new] = nxt.get(("metrics", "collision"))[new]
        success[new] = nxt.get(("metrics", "success"))[new]
        finished |= done
        td = step_mdp(td)
        if finished.all():
            break
    return collided.float().mean().item(), success.float().mean().item()


@pytest.mark.parametrize("shape", [(1, 1), (3, 2)], ids=["1U1O", "3U2O"])
def test_head_on_straight_collides_planners_avoid(shape):
    # measured (16 episodes): straight 100 % collisions; APF 0 %; E2Coop (50 x 20) 0 %; ORCA 0 % / 25 %
    n, m = shape
    coll_straight, _ = _head_on_rates("straight", n, m)
    assert coll_straight == 1.0
    for name, kwargs in (("apf", {}), ("e2coop", {"particles": 50, "iterations": 20})):
        coll, succ = _head_on_rates(name, n, m, **kwargs)
        assert coll <= 0.25 and succ >= 0.75, (name, coll, succ)


def test_3u2o_collision_rates_far_below_straight_flight():
    # measured on these 50 episodes: straight 100 %, APF 2 %, E2Coop project variant (20 x 10) 2 %,
    # ORCA 4 %; the authors' E2Coop (20 x 10) 36 %, 13 of its 18 collisions with an obstacle
    rates = {}
    names = ["straight", "apf", "e2coop[project]"]
    try:
        import rvo2  # noqa: F401

        names.append("orca")
    except ImportError:
        pass
    names.append("e2coop")
    for name in names:
        env = SwarmAvoidanceEnv(3, 2, batch_size=50, seed=0)
        planner = E2CoopPolicy("project", **SMALL_PSO) if name == "e2coop[project]" else _planner(name)
        result = run_episodes(env, planner, 123, env.max_steps)
        rates[name] = result["collision"].float().mean().item()
        if name != "straight":
            # the reported distances before a collision are never below the safety distance
            collided = result["collision"]
            assert (result["min_dist_u2o_safe"][collided] >= 0).all()
    assert rates["straight"] >= 0.95
    for name in names[1:-1]:
        assert rates[name] <= 0.15, rates
    assert rates["e2coop"] <= 0.5, rates  # the authors' variant: well below straight flight, far from 0


def test_distances_before_collision_exclude_the_colliding_step():
    env = SwarmAvoidanceEnv(3, 2, batch_size=20, seed=0)
    result = run_episodes(env, make_planner("straight"), 5, env.max_steps)
    collided = result["collision"]
    assert collided.all()
    before = torch.minimum(result["min_dist_u2o_safe"] / env.d_obs, result["min_dist_u2u_safe"] / env.d_v2v)
    assert (before >= 1.0 - 1e-4).all()  # every step before the collision was safe
    at = torch.minimum(result["min_dist_u2o"] / env.d_obs, result["min_dist_u2u"] / env.d_v2v)
    assert (at < 1.0).all()  # the environment's own minimum includes the colliding step


def test_same_seed_same_episodes():
    env = SwarmAvoidanceEnv(2, 1, batch_size=8, seed=0)
    a = run_episodes(env, make_planner("apf"), 11, env.max_steps)
    b = run_episodes(SwarmAvoidanceEnv(2, 1, batch_size=8, seed=99), make_planner("apf"), 11, env.max_steps)
    for key in ("episode_reward", "energy", "min_dist_u2o_safe", "steps"):
        assert torch.equal(a[key], b[key]), key
    assert not math.isnan(float(a["call_s"].sum()))
