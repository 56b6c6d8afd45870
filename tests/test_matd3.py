"""MATD3 (``algo=matd3``): TD3's delayed policy update on the MADDPG learner."""
from __future__ import annotations

import pytest
import torch

from code_torchrl.algorithms import ALGORITHMS, ExplorationConfig, TaskSpec
from code_torchrl.errors import ConfigError
from code_torchrl.train import Trainer
from test_algorithms import make_cfg
from test_loss_code import OBS, S, make_batch

pytestmark = pytest.mark.usefixtures("seeded_quiet_losses")


def _snapshot(params) -> list[torch.Tensor]:
    return [p.detach().clone() for p in params]


def _moved(before, params) -> bool:
    return any(not torch.equal(a, b.detach()) for a, b in zip(before, params))


def _learner(delay: int):
    cfg = ALGORITHMS["matd3"](policy_delay=delay)
    cfg.check()
    return cfg.build(TaskSpec(n_agents=3, obs_shape=OBS, state_dim=S), ExplorationConfig())


@pytest.mark.parametrize("steps_before, actor_steps",
                         [(0, [False, True, False, True]), (1, [True, False, True, False])])
def test_actor_and_targets_step_on_every_second_critic_step(steps_before, actor_steps):
    learner = _learner(2)
    batch = make_batch()
    actor, critic = learner.parameters["actor"], learner.parameters["critic"]
    targets = list(learner.loss.target_value_network_params.values(True, True))
    seen = []
    for _ in actor_steps:
        a, c, t = _snapshot(actor), _snapshot(critic), _snapshot(targets)
        _, steps = learner.update_off_policy(lambda: batch, 1, steps_before + len(seen))
        assert _moved(c, critic) and steps["critic"] == 1
        seen.append(_moved(a, actor))
        assert _moved(t, targets) is seen[-1] and steps["actor"] == int(seen[-1])
    assert seen == actor_steps


def test_delay_one_steps_everything_every_time():
    learner = _learner(1)
    batch = make_batch()
    _, steps = learner.update_off_policy(lambda: batch, 3, 0)
    assert steps == {"actor": 3, "critic": 3}


def test_matd3_is_maddpg_with_the_delay_and_every_td3_stabiliser():
    matd3, maddpg = ALGORITHMS["matd3"](), ALGORITHMS["maddpg"]()
    assert (matd3.policy_delay, maddpg.policy_delay) == (2, 1)
    assert matd3.twin_critic and matd3.target_actor and matd3.target_noise > 0
    cfg = make_cfg(".", "algo=matd3", "learner=paper", small=False)  # nothing of MATD3's is switched off
    assert (cfg.algo.policy_delay, cfg.algo.twin_critic, cfg.algo.target_actor) == (2, True, True)


@pytest.mark.parametrize("value", [0, -1])
def test_a_bad_policy_delay_is_refused_in_one_line(value):
    with pytest.raises(ConfigError, match=rf"^algo.policy_delay={value} is invalid; allowed: an int >= 1$"):
        ALGORITHMS["matd3"](policy_delay=value).check()


def test_a_resumed_run_keeps_the_phase_of_the_delay(tmp_path):
    whole = Trainer(make_cfg(tmp_path / "whole", "algo=matd3", "algo.updates_per_episode=0.375")).run()
    Trainer(make_cfg(tmp_path / "split", "algo=matd3", "algo.updates_per_episode=0.375", "train.episodes=8")).run()
    split = Trainer(make_cfg(tmp_path / "split", "algo=matd3", "algo.updates_per_episode=0.375",
                             "train.resume=true")).run()
    assert whole["gradient_steps"] == split["gradient_steps"]
    assert whole["gradient_steps"]["actor"] == whole["gradient_steps"]["critic"] // 2
