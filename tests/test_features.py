"""EgoFrameFeatures: the actor's and critic's view of an observation in the UAV's own frame."""
from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.models import CentralCritic, EgoFrameFeatures


def rotate(obs: torch.Tensor, angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    x, y = obs[..., 0], obs[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1)


@settings(max_examples=25, deadline=None)
@given(angle=st.floats(-math.pi, math.pi), seed=st.integers(0, 1000))
def test_features_do_not_change_when_the_world_rotates(angle, seed):
    env = SwarmAvoidanceEnv(3, 2, batch_size=4, seed=seed)
    obs = env.reset()["agents", "observation"]
    feats = EgoFrameFeatures(obs.shape[2:])
    a, b = feats(obs), feats(rotate(obs, angle))
    skip = 2  # the ego's absolute position stays in the world frame on purpose
    torch.testing.assert_close(a[..., skip:], b[..., skip:], atol=1e-5, rtol=1e-5)


def test_target_ahead_is_straight_ahead_and_unit_direction_is_appended():
    obs = torch.zeros(1, 3, 4, 2)
    obs[0, 0, 1] = torch.tensor([0.0, 1.0])  # flying north
    obs[0, 0, 2] = torch.tensor([-0.2, 0.0])  # target to the west: the UAV's left
    out = EgoFrameFeatures((3, 4, 2))(obs)
    assert out.shape == (1, 3 * 8 + 3)
    torch.testing.assert_close(out[0, 2:4], torch.tensor([1.0, 0.0]))  # own velocity = forward
    torch.testing.assert_close(out[0, -3:], torch.tensor([0.0, 1.0, 0.2]))  # left, distance 0.2


def test_arrived_uav_keeps_world_frame_and_critic_accepts_features():
    obs = torch.randn(5, 2, 3, 4, 2)
    obs[:, :, 0, 1] = 0.0  # arrived: no velocity
    feats = EgoFrameFeatures((3, 4, 2))
    out = feats(obs)
    torch.testing.assert_close(out[..., : 3 * 8], obs.flatten(-3))
    critic = CentralCritic(2, 24, 10, features=feats)
    q = critic(torch.randn(5, 1, 10), obs.flatten(-4).unsqueeze(1), torch.rand(5, 7, 2))
    assert q.shape == (5, 7, 1) and torch.isfinite(q).all()


def test_closest_approach_of_a_head_on_object_and_of_a_passing_one():
    from code_torchrl.models import ClosestApproachFeatures

    obs = torch.zeros(1, 4, 4, 2)
    obs[0, 0, 1] = torch.tensor([1.0, 0.0])  # ego flies east at the UAV speed
    obs[0, 1, 0] = torch.tensor([0.6, 0.0])  # head-on, 0.6 ranges ahead, flying west at half speed
    obs[0, 1, 1] = torch.tensor([-0.5, 0.0])
    obs[0, 2, 0] = torch.tensor([0.3, 0.2])  # standing still, 0.2 ranges to the side
    # row 3 is not sensed (all zero)
    feats = ClosestApproachFeatures((4, 4, 2), max_tau=2.0)
    out = feats(obs)
    assert out.shape == (1, 4 * 8 + 3 + 2 * 3) == (1, feats.out_dim)
    tau, miss = out[0, -6:-3], out[0, -3:]
    torch.testing.assert_close(tau, torch.tensor([0.4, 0.3, 2.0]))  # 0.6 / 1.5 closing; 0.3 / 1; not sensed
    torch.testing.assert_close(miss, torch.tensor([0.0, 0.2, 1.0]), atol=1e-6, rtol=0)


def test_closest_approach_is_in_the_past_for_a_receding_object():
    from code_torchrl.models import ClosestApproachFeatures

    obs = torch.zeros(1, 2, 4, 2)
    obs[0, 0, 1] = torch.tensor([1.0, 0.0])
    obs[0, 1, 0] = torch.tensor([-0.3, 0.4])  # behind and to the side, ego flies away
    out = ClosestApproachFeatures((2, 4, 2))(obs)
    torch.testing.assert_close(out[0, -2:], torch.tensor([0.0, 0.5]))  # now is the closest: distance 0.5


def test_feature_choices_of_the_config_are_the_models():
    from hydra import compose, initialize_config_module

    from code_torchrl.config import register_configs, validate
    from code_torchrl.errors import ConfigError
    from code_torchrl.models import FEATURES, make_features

    register_configs()  # the schema conf/config.yaml composes onto (the test passed only after one that did this)
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        for key in ("actor_features", "critic_features"):
            cfg = compose("config", overrides=["run_dir=.", f"algo.{key}=polar"])
            try:
                validate(cfg)
            except ConfigError as err:
                assert f"algo.{key}='polar' is invalid; allowed: {' | '.join(FEATURES)}" == str(err)
            else:
                raise AssertionError(f"an unknown algo.{key} was accepted")
    try:
        make_features("polar", (3, 4, 2))
    except ValueError as err:
        assert "'polar'" in str(err) and "ego_approach" in str(err)
    else:
        raise AssertionError("an unknown feature name was accepted")
