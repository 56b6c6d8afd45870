"""``docs/extending.md`` walked through: a reward mode and a scenario added from outside the package."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from code_torchrl.envs import REWARD_MODES, SwarmAvoidanceEnv, register_reward_mode
from code_torchrl.train import train
from test_train import make_cfg


def compose_run(run_dir: Path, *overrides: str):
    """A run of a few episodes: enough to build, collect, update and evaluate once."""
    return make_cfg(run_dir, "train.episodes=16", "train.eval_every=16", "train.eval_episodes=4", *overrides)


@pytest.fixture
def best_uav_mode():
    """The toy reward mode of the page: the team is paid what its best-aligned UAV earns."""
    register_reward_mode("best", lambda r: r.amax(-1))
    yield "best"
    REWARD_MODES.pop("best")


@pytest.mark.parametrize("B", [1, 8])
def test_a_registered_reward_mode_pays_the_team_in_both_kernels(best_uav_mode, B):
    # no collision, success or exit terms: the team reward is the mode's alone
    env = SwarmAvoidanceEnv(3, 2, batch_size=B, reward=best_uav_mode, r_collide=0.0, r_target=0.0, seed=3)
    assert env.use_scalar_step == (B == 1)
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(10):
        state = env.get_state()
        td["agents", "action"] = torch.rand(B, 3, 1, generator=g) * 2 - 1
        nxt = env.step(td)["next"]
        _, want = env.rules.step(state, td["agents", "action"].squeeze(-1))
        r_i = nxt["agents", "individual_reward"].squeeze(-1)
        torch.testing.assert_close(nxt["agents", "reward"][:, 0, 0], r_i.amax(-1), atol=1e-6, rtol=0)
        torch.testing.assert_close(nxt["agents", "reward"][:, 0, 0], want.team_reward, atol=1e-5, rtol=0)
        td = env.step_mdp(td)


def test_a_registered_reward_mode_trains_and_a_taken_name_is_refused(best_uav_mode, tmp_path):
    summary = train(compose_run(tmp_path, f"reward={best_uav_mode}"))
    assert summary["reward"] == best_uav_mode and summary["episodes"] >= 16
    with pytest.raises(ValueError, match="name='ave' is invalid; allowed: a new, non-empty name"):
        register_reward_mode("ave", lambda r: r.sum(-1))
    with pytest.raises(ValueError, match=re.escape("reward='worst' is invalid; allowed: ave | min | best")):
        SwarmAvoidanceEnv(reward="worst")


def test_a_scenario_is_one_yaml_file_in_the_env_group(tmp_path):
    conf = tmp_path / "conf"
    (conf / "env").mkdir(parents=True)
    (conf / "env" / "4u2o.yaml").write_text(
        "# Four UAVs, two obstacles. Other fields: EnvConfig defaults.\n"
        "name: 4u2o\nn_uavs: 4\nn_obstacles: 2\nformation_spacing: 25.0\n"
    )
    run = tmp_path / "run"
    cfg = compose_run(run, f"hydra.searchpath=[file://{conf}]", "env=4u2o")
    assert (cfg.env.n_uavs, cfg.env.n_obstacles, cfg.env.timeout) == (4, 2, "terminate")  # the objective still applies
    summary = train(cfg)
    assert summary["env"] == "4u2o" and summary["episodes"] >= 16
    saved = OmegaConf.load(run / "config.yaml")
    assert (saved.env.name, saved.env.n_uavs, saved.env.n_obstacles) == ("4u2o", 4, 2)
