"""Leaving the arena: a truncation by default, a termination with leave_arena="terminate"."""
from __future__ import annotations

import pytest
import torch

from code_torchrl.envs import SwarmAvoidanceEnv


@pytest.mark.parametrize("batch", [1, 3])  # B = 1 runs the scalar step, B > 1 the tensor step
@pytest.mark.parametrize("mode, terminated", [("truncate", False), ("terminate", True)])
def test_flying_out_ends_the_episode_as_configured(batch, mode, terminated):
    env = SwarmAvoidanceEnv(1, 0, batch_size=batch, seed=0, leave_arena=mode, max_steps=200)
    td = env.reset()
    td.set(("agents", "action"), torch.zeros(batch, 1, 1))
    heading = env.uav_heading
    heading[:] = torch.pi  # fly west, away from the target and out of the arena
    env.uav_heading = heading
    env.refresh_derived()
    for _ in range(200):
        td = env.step(td)
        if td["next", "done"].all():
            break
        td = env.step_mdp(td)
        td.set(("agents", "action"), torch.zeros(batch, 1, 1))
    nxt = td["next"]
    assert nxt["done"].all()
    assert bool(nxt["terminated"].all()) is terminated and bool(nxt["truncated"].any()) is not terminated
    assert not nxt["metrics", "success"].any() and not nxt["metrics", "collision"].any()


def test_unknown_leave_arena_value_is_rejected():
    with pytest.raises(ValueError, match="leave_arena='bounce' is invalid; allowed: truncate | terminate"):
        SwarmAvoidanceEnv(2, 1, leave_arena="bounce")


@pytest.mark.parametrize("batch", [1, 3])
def test_exit_penalty_is_added_on_the_step_a_uav_flies_out(batch):
    rewards = {}
    for r_exit in (0.0, -7.0):
        env = SwarmAvoidanceEnv(1, 0, batch_size=batch, seed=0, leave_arena="terminate", max_steps=200, r_exit=r_exit)
        td = env.reset()
        heading = env.uav_heading
        heading[:] = torch.pi
        env.uav_heading = heading
        env.refresh_derived()
        trace = []
        for _ in range(200):
            td.set(("agents", "action"), torch.zeros(batch, 1, 1))
            td = env.step(td)
            trace.append(td["next", "agents", "reward"][:, 0, 0].clone())
            if td["next", "done"].all():
                break
            td = env.step_mdp(td)
        rewards[r_exit] = torch.stack(trace)
    free, penalised = rewards[0.0], rewards[-7.0]
    assert free.shape == penalised.shape  # the same flight
    torch.testing.assert_close(penalised[:-1], free[:-1])
    torch.testing.assert_close(penalised[-1], free[-1] - 7.0)


def test_non_finite_exit_penalty_is_rejected():
    with pytest.raises(ValueError, match="r_exit=nan is invalid; allowed: a finite number"):
        SwarmAvoidanceEnv(2, 1, r_exit=float("nan"))
