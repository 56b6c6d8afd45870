"""``train.init_from``: a run that starts from another run's networks (a curriculum stage)."""
from __future__ import annotations

import pytest
import torch

from code_torchrl.checkpoint import load_checkpoint
from code_torchrl.config import ConfigError
from code_torchrl.train import Trainer
from test_algorithms import make_cfg

SET = ("algo.actor_encoder=set", "algo.critic_encoder=set")


def _networks(loss) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in loss.state_dict().items() if "network_params" in k}


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("stage1")
    Trainer(make_cfg(run, "env=2u1o", *SET)).run()
    return run / "checkpoint.pt"


def test_a_set_run_starts_another_swarm_from_the_networks_it_ended_with(tmp_path, small_run):
    trainer = Trainer(make_cfg(tmp_path, "env=3u2o", *SET, f"train.init_from={small_run}"))
    saved = load_checkpoint(small_run)["learner"]["loss"]
    now = _networks(trainer.learner.loss)
    assert now and all(torch.equal(now[k], saved[k]) for k in now)
    fresh = _networks(Trainer(make_cfg(tmp_path / "fresh", "env=3u2o", *SET)).learner.loss)
    assert any(not torch.equal(now[k], fresh[k]) for k in now)
    summary = trainer.run()
    assert summary["episodes"] == 16 and summary["gradient_steps"]["critic"] == summary["updates"] > 0


def test_a_flat_network_of_another_size_is_refused_in_one_line_before_anything_is_written(tmp_path, small_run):
    with pytest.raises(ConfigError,
                       match=r"^train.init_from=.* is invalid here: its networks \(algo.actor_encoder=set, "
                             r"algo.critic_encoder=set, 2U1O\) do not fit this run's; flat encoders fix the "
                             r"swarm size, algo.actor_encoder=set and algo.critic_encoder=set carry over$"):
        Trainer(make_cfg(tmp_path / "flat", "env=3u2o", f"train.init_from={small_run}"))
    assert not (tmp_path / "flat").exists() or not any((tmp_path / "flat").iterdir())


def test_another_algorithms_networks_are_refused(tmp_path, small_run):
    with pytest.raises(ConfigError, match=r"^train.init_from=.* is invalid here: its networks are algo=code's, this "
                                          r"run trains algo=vdn$"):
        Trainer(make_cfg(tmp_path, "env=2u1o", "algo=vdn", f"train.init_from={small_run}"))


def test_a_missing_checkpoint_is_refused_in_one_line(tmp_path):
    with pytest.raises(ConfigError,
                       match=r"^train.init_from='nowhere.pt' is invalid; allowed: a code-train checkpoint"):
        Trainer(make_cfg(tmp_path, "train.init_from=nowhere.pt"))


def test_a_resumed_run_continues_from_its_own_checkpoint_not_the_init(tmp_path, small_run):
    args = ("env=3u2o", *SET, f"train.init_from={small_run}")
    Trainer(make_cfg(tmp_path, *args, "train.episodes=8")).run()
    own = load_checkpoint(tmp_path / "checkpoint.pt")["learner"]["loss"]
    resumed = Trainer(make_cfg(tmp_path, *args, "train.resume=true"))
    now = _networks(resumed.learner.loss)
    assert all(torch.equal(now[k], own[k]) for k in now)
