"""Leaving the arena: a truncation by default, a termination with leave_arena="terminate"."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDictBase

from code_torchrl.envs import SwarmAvoidanceEnv


def fly_west(batch: int, **env_kwargs) -> tuple[TensorDictBase, torch.Tensor]:
    """One UAV flies straight west, away from its target and out of the arena.

    Returns the last step's tensordict and the team reward of every step ``[T, batch]``.
    """
    env = SwarmAvoidanceEnv(1, 0, batch_size=batch, seed=0, max_steps=200, **env_kwargs)
    td = env.reset()
    heading = env.uav_heading
    heading[:] = torch.pi
    env.uav_heading = heading
    env.refresh_derived()
    rewards = []
    for _ in range(200):
        td.set(("agents", "action"), torch.zeros(batch, 1, 1))
        td = env.step(td)
        rewards.append(td["next", "agents", "reward"][:, 0, 0].clone())
        if td["next", "done"].all():
            break
        td = env.step_mdp(td)
    return td, torch.stack(rewards)


@pytest.mark.parametrize("batch", [1, 3])  # B = 1 runs the scalar step, B > 1 the tensor step
@pytest.mark.parametrize("mode, terminated", [("truncate", False), ("terminate", True)])
def test_flying_out_ends_the_episode_as_configured(batch, mode, terminated):
    td, _ = fly_west(batch, leave_arena=mode)
    nxt = td["next"]
    assert nxt["done"].all()
    assert bool(nxt["terminated"].all()) is terminated and bool(nxt["truncated"].any()) is not terminated
    assert not nxt["metrics", "success"].any() and not nxt["metrics", "collision"].any()


def test_unknown_leave_arena_value_is_rejected():
    with pytest.raises(ValueError, match="leave_arena='bounce' is invalid; allowed: truncate | terminate"):
        SwarmAvoidanceEnv(2, 1, leave_arena="bounce")


@pytest.mark.parametrize("batch", [1, 3])
def test_exit_penalty_is_added_on_the_step_a_uav_flies_out(batch):
    (_, free), (_, penalised) = (fly_west(batch, leave_arena="terminate", r_exit=r) for r in (0.0, -7.0))
    assert free.shape == penalised.shape  # the same flight
    torch.testing.assert_close(penalised[:-1], free[:-1])
    torch.testing.assert_close(penalised[-1], free[-1] - 7.0)


def test_non_finite_exit_penalty_is_rejected():
    with pytest.raises(ValueError, match="r_exit=nan is invalid; allowed: a finite number"):
        SwarmAvoidanceEnv(2, 1, r_exit=float("nan"))
