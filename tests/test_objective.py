"""The objective as configured: the mission default, the paper's setting, and the presets."""
from __future__ import annotations

import pytest
import torch
from hydra import compose, initialize_config_module

from code_torchrl.algorithms import build_learner
from code_torchrl.checkpoint import load_checkpoint, save_checkpoint
from code_torchrl.environment import make_env
from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.models import CriticEnsemble
from code_torchrl.train import train
from code_torchrl.trained_actor import load_actor
from test_train import make_cfg


def _compose(*overrides: str):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_mission_objective_is_the_default_and_the_paper_is_one_override():
    mission, paper = _compose().env, _compose("objective=paper").env
    assert (mission.timeout, mission.absorbing_success, mission.observe_time) == ("terminate", True, True)
    assert mission.r_energy > 0
    assert ((paper.timeout, paper.absorbing_success, paper.observe_time, paper.r_energy)
            == ("truncate", False, False, 0.0))
    cls = SwarmAvoidanceEnv()
    assert (cls.timeout, cls.absorbing_success, cls.observe_time, cls.r_energy) == ("truncate", False, False, 0.0)


def test_mission_exit_is_the_mission_with_exits_as_costly_as_collisions():
    mission, exit_ = _compose().env, _compose("objective=mission_exit").env
    assert mission.r_exit == 0.0 and exit_.r_exit == exit_.r_collide == -10.0
    assert {k: v for k, v in exit_.items() if k != "r_exit"} == {k: v for k, v in mission.items() if k != "r_exit"}
    assert _compose("objective=mission_exit", "env.r_collide=-5").env.r_exit == -5.0  # tied to the collision


def test_presets_set_scenario_and_budget():
    cfg = _compose("+preset=3u2o")
    assert (cfg.env.name, cfg.env.n_uavs, cfg.env.n_obstacles, cfg.train.episodes) == ("3u2o", 3, 2, 6000)
    assert cfg.env.timeout == "terminate"  # the preset keeps the objective
    assert cfg.algo.updates_per_episode == 2 and _compose().algo.updates_per_episode == 1
    assert cfg.train.shield and not _compose().train.shield and not _compose("+preset=2u1o").train.shield
    assert _compose("+preset=2u1o").train.episodes == 3000
    assert cfg.env.r_energy == 2.0 and _compose().env.r_energy == 0.5 and _compose("+preset=2u1o").env.r_energy == 0.5
    assert _compose("+preset=3u2o", "env.r_energy=0.5").env.r_energy == 0.5  # the earlier result commands


def test_the_env_of_a_run_follows_the_objective():
    env = make_env(_compose(), 4, 0).base_env
    assert env.timeout == "terminate" and env.absorbing_success and env.observe_time
    assert env.state_dim == 6 * 2 + 4 * 1 + 1
    td = env.reset()
    assert torch.equal(td["state"][:, -1], torch.ones(4))  # the whole horizon is left


def test_timeout_ends_a_hovering_free_episode_as_termination():
    env = SwarmAvoidanceEnv(1, 0, max_steps=3, timeout="terminate")
    td = env.reset()
    env.uav_heading = env.uav_heading + torch.pi  # fly away from the target: no arrival
    for _ in range(3):
        td["agents", "action"] = torch.zeros(1, 1, 1)
        td = env.step(td)
        nxt = td["next"]
        td = env.step_mdp(td)
    assert bool(nxt["terminated"]) and not bool(nxt["truncated"]) and not bool(nxt["metrics", "success"])


def test_default_learner_has_twin_critics_and_a_target_actor():
    cfg = _compose()
    learner = build_learner(cfg, make_env(cfg, 2, 0))
    assert isinstance(learner.loss.value_network, CriticEnsemble) and learner.loss.use_target_actor
    paper = _compose("+experiment=table1")
    learner = build_learner(paper, make_env(paper, 2, 0))
    assert not isinstance(learner.loss.value_network, CriticEnsemble) and not learner.loss.use_target_actor


@pytest.mark.parametrize("kwargs, message", [
    ({"timeout": "stop"}, "timeout='stop' is invalid; allowed: truncate | terminate"),
    ({"r_energy": -1.0}, "r_energy=-1.0 is invalid"),
    ({"absorbing_success": 1}, "absorbing_success=1 is invalid"),
])
def test_bad_objective_values_are_one_line_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SwarmAvoidanceEnv(**kwargs)


def test_checkpoint_from_before_the_new_options_still_loads(tmp_path):
    """A run saved without the objective and learner keys loads with the paper's values for them."""
    run = tmp_path / "run"
    train(make_cfg(run, "objective=paper", "algo.twin_critic=false", "algo.target_actor=false"))
    state = load_checkpoint(run / "checkpoint.pt")
    for key in ("timeout", "absorbing_success", "r_energy", "observe_time"):
        del state["config"]["env"][key]
    for key in ("target_actor", "twin_critic", "target_noise", "target_noise_clip", "lambda_return", "baseline_every"):
        del state["config"]["algo"][key]
    del state["learner"]["loss"]["forward_calls"]
    save_checkpoint(tmp_path / "old.pt", state)
    actor, config = load_actor(str(tmp_path / "old.pt"))
    new, _ = load_actor(str(run / "checkpoint.pt"))
    for p, q in zip(actor.parameters(), new.parameters()):
        assert torch.equal(p, q)


def test_a_safety_margin_widens_the_training_episodes_only(tmp_path):
    from code_torchrl.config import ConfigError, validate
    from code_torchrl.train import Trainer

    cfg = _compose("train.safety_margin=5", f"run_dir={tmp_path}", "train.num_envs=4", "train.eval_episodes=4")
    trainer = Trainer(cfg)
    assert (trainer.env.base_env.d_obs, trainer.env.base_env.d_v2v) == (15.0, 15.0)
    for env in (trainer.val_env, trainer.test_env):
        assert (env.base_env.d_obs, env.base_env.d_v2v) == (10.0, 10.0)
    assert cfg.env.d_obs == 10.0  # the run's own config keeps the task's distance
    with pytest.raises(ConfigError, match="train.safety_margin=-1.0 is invalid"):
        validate(_compose("train.safety_margin=-1"))
