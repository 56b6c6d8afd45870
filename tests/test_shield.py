"""The one-step safety shield (``models.OneStepShield``, ``train.shield``, ``code-eval policies=[shield:PATH]``)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from tensordict import TensorDict

from code_torchrl.config import ConfigError, validate
from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.models import OneStepShield
from code_torchrl.planners import ActorPolicy
from code_torchrl.train import Trainer

sys.path.insert(0, str(Path(__file__).parent))
from _checkpoints import write_untrained_checkpoint  # noqa: E402
from test_env_regression import random_state  # noqa: E402


def _shielded(env: SwarmAvoidanceEnv, state, action: torch.Tensor, buffer: float = 1.0):
    shield = OneStepShield(env.rules, env.n_uavs, env.n_obstacles, buffer=buffer)
    td = TensorDict({("agents", "observation"): env.rules.observe(state).observation,
                     ("agents", "action"): action.unsqueeze(-1).clone()}, batch_size=action.shape[:1])
    margin = shield.margins(td["agents", "observation"], torch.cat([action.unsqueeze(-1), shield.turns.expand(*action.shape, -1)], -1))
    return shield(td)["agents", "action"][..., 0], margin, shield


def test_safe_actions_pass_and_unsafe_ones_turn_to_a_collision_free_step():
    # one UAV that senses everything: the shield's prediction is then exact
    env = SwarmAvoidanceEnv(n_uavs=1, n_obstacles=3, fov_deg=360.0, sensing_range=1000.0, batch_size=[1])
    state = random_state(env.rules, 1, 3, 2, 2048, torch.Generator().manual_seed(0))
    state.arrived[:] = False
    action = 2 * torch.rand(2048, 1, generator=torch.Generator().manual_seed(1)) - 1
    out, margin, shield = _shielded(env, state, action)
    _, before = env.rules.step(state, action)
    _, after = env.rules.step(state, out)
    kept = margin[..., 0] >= 1.0  # [B, 1]: the actor's action keeps the buffer
    assert torch.equal(out[kept], action[kept])
    assert shield.last_overridden == int((~kept).sum()) > 0
    avoidable = (margin >= 1.0).any(-1).squeeze(-1)
    assert bool(before.collision[avoidable].any())  # the test has collisions to avoid
    assert not bool(after.collision[avoidable].any())
    assert bool((after.min_dist_u2o[avoidable] >= env.rules.d_obs + 1.0 - 1e-3).all())


def test_the_shield_turns_as_little_as_it_can():
    env = SwarmAvoidanceEnv(n_uavs=1, n_obstacles=3, fov_deg=360.0, sensing_range=1000.0, batch_size=[1])
    state = random_state(env.rules, 1, 3, 2, 512, torch.Generator().manual_seed(2))
    state.arrived[:] = False
    action = torch.zeros(512, 1)
    out, margin, shield = _shielded(env, state, action)
    changed = out != action
    safe = margin[..., 1:] >= 1.0
    nearest = torch.where(safe, shield.turns.abs(), torch.inf).amin(-1)  # the smallest safe turn on the grid
    has_safe = safe.any(-1)
    assert torch.equal(out.abs()[changed & has_safe], nearest[changed & has_safe])


def test_other_turns_checks_the_worst_turn_of_each_sensed_uav():
    # two UAVs that sense each other, no obstacle: the margin is the nearest swept approach over the other's turns
    env = SwarmAvoidanceEnv(n_uavs=2, n_obstacles=0, fov_deg=360.0, sensing_range=1000.0, batch_size=[1])
    rules, k = env.rules, 5
    state = random_state(rules, 2, 0, 2, 256, torch.Generator().manual_seed(3))
    state.arrived[:] = False
    observation = rules.observe(state).observation
    candidates = torch.linspace(-1.0, 1.0, 7).expand(256, 2, 7)
    margin = OneStepShield(rules, 2, 0, other_turns=k).margins(observation, candidates)  # [B, 2, 7]
    active = torch.ones(256, 1, dtype=torch.bool)
    expected = torch.full((256, 2, 7), torch.inf)
    for ego, other in ((0, 1), (1, 0)):
        for j, a in enumerate(candidates[0, 0]):
            _, _, v_ego = rules._fly(state.uav_heading[:, ego:ego + 1], a.expand(256, 1), active)
            for t in torch.linspace(-1.0, 1.0, k):
                _, _, v_other = rules._fly(state.uav_heading[:, other:other + 1], t.expand(256, 1), active)
                d = rules.swept(state.uav_pos[:, ego], v_ego[:, 0], state.uav_pos[:, other], v_other[:, 0])
                expected[:, ego, j] = torch.minimum(expected[:, ego, j], d - rules.d_v2v)
    assert torch.allclose(margin, expected, atol=1e-3)
    straight = OneStepShield(rules, 2, 0).margins(observation, candidates)
    assert bool((margin <= straight + 1e-4).all()) and bool((margin < straight - 1e-2).any())


def test_where_no_turn_is_safe_from_the_others_worst_turn_the_constant_velocity_check_decides():
    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, fov_deg=360.0, sensing_range=1000.0, batch_size=[1])
    state = random_state(env.rules, 3, 2, 2, 1024, torch.Generator().manual_seed(4))
    state.arrived[:] = False
    observation = env.rules.observe(state).observation
    action = (2 * torch.rand(1024, 3, 1, generator=torch.Generator().manual_seed(5)) - 1)
    cautious = OneStepShield(env.rules, 3, 2, other_turns=5)
    plain = OneStepShield(env.rules, 3, 2)
    out, _ = cautious.correct(observation, action)
    reference, _ = plain.correct(observation, action)
    grid = torch.cat([action, cautious.turns.expand(1024, 3, -1)], -1)
    worst_safe = (cautious.margins(observation, grid) >= cautious.buffer).any(-1)  # [B, n]
    assert bool(worst_safe.any()) and bool((~worst_safe).any())
    assert torch.equal(out[~worst_safe], reference[~worst_safe])
    flown = torch.cat([out, cautious.turns.expand(1024, 3, -1)], -1)
    assert bool((cautious.margins(observation, flown)[..., 0][worst_safe] >= cautious.buffer).all())


def test_bad_shield_settings_are_one_line_errors(tmp_path):
    env = SwarmAvoidanceEnv(n_uavs=2, n_obstacles=1, batch_size=[1])
    with pytest.raises(ValueError, match="candidates=1 is invalid"):
        OneStepShield(env.rules, 2, 1, candidates=1)
    with pytest.raises(ValueError, match="buffer=-1.0 is invalid"):
        OneStepShield(env.rules, 2, 1, buffer=-1.0)
    with pytest.raises(ValueError, match="other_turns=0 is invalid"):
        OneStepShield(env.rules, 2, 1, other_turns=0)
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfg = compose("config", overrides=["train.shield_buffer=-2"])
        turns = compose("config", overrides=["train.shield_other_turns=0"])
        coma = compose("config", overrides=["algo=coma", "train.shield=true", f"run_dir={tmp_path}",
                                            "train.num_envs=2", "train.eval_episodes=2"])
    with pytest.raises(ConfigError, match="train.shield_buffer=-2.0 is invalid"):
        validate(cfg)
    with pytest.raises(ConfigError, match="train.shield_other_turns=0 is invalid"):
        validate(turns)
    with pytest.raises(ConfigError, match="train.shield=true needs a continuous actor; algo=coma"):
        Trainer(coma)


def test_a_shielded_run_collects_and_evaluates_through_the_shield(tmp_path):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfg = compose("config", overrides=["env=3u2o", "train.shield=true", f"run_dir={tmp_path}",
                                           "train.num_envs=2", "train.eval_episodes=2"])
    trainer = Trainer(cfg)
    for policy in (trainer.learner.policy, trainer.learner.eval_policy):
        assert isinstance(policy[-1], OneStepShield)
        assert policy[-1].rules.d_obs == cfg.env.d_obs


def test_code_eval_flies_a_checkpoint_through_the_shield(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "checkpoint.pt", env="3u2o")
    policy = ActorPolicy.from_checkpoint(str(ckpt), shield_buffer=2.0, shield_other_turns=3)
    assert policy.needs_env
    env = SwarmAvoidanceEnv(n_uavs=3, n_obstacles=2, batch_size=[4])
    policy.bind(env)
    assert isinstance(policy.module[-1], OneStepShield) and policy.module[-1].buffer == 2.0
    assert policy.module[-1].other_turns == 3
    assert not ActorPolicy.from_checkpoint(str(ckpt)).needs_env
