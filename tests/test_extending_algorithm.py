"""docs/extending.md, "Adding an algorithm", done from a test file: a loss, a config dataclass, a YAML.

The toy algorithm regresses each agent's own ``Q_i(o_i, a_i)`` on the team reward and lets
the shared actor ascend it. It is registered here instead of in
``code_torchrl/algorithms/``, and its YAML lies in a folder on Hydra's search path.
"""
from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.core.config_store import ConfigStore
from hydra.errors import ConfigCompositionException
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives.utils import distance_loss

from code_torchrl.algorithms import (
    ALGORITHMS,
    ExplorationConfig,
    Learner,
    OffPolicyConfig,
    TaskSpec,
    algo_config,
    register_algorithm,
)
from code_torchrl.config import validate
from code_torchrl.environment import make_env
from code_torchrl.errors import check
from code_torchrl.losses import EpisodeLoss, td_target
from code_torchrl.models import AgentCritic, EgoFrameFeatures
from code_torchrl.train import Trainer
from code_torchrl.trained_actor import load_actor


# 1. the loss (losses/toy.py)
class ToyLoss(EpisodeLoss):
    """``Q_i(o_i, a_i)`` of each agent regressed on the team reward; the actor ascends ``Q_i(o_i, pi(o_i))``."""

    out_keys = ["loss_actor", "loss_value", "q_agent"]
    uses_state = False

    def __init__(self, actor: nn.Module, critic: nn.Module, *, n_agents: int, gamma: float):
        super().__init__()
        self.n_agents, self.gamma = n_agents, gamma
        self._init_actor_critic(actor, critic)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        batch, loc, next_loc = self.compact_with_actor(self.checked_batch(tensordict))
        obs = batch.observation.reshape(*batch.action.shape, -1)
        next_obs = batch.next_observation.reshape(*batch.action.shape, -1)
        q = self._call_critic(self.value_network_params, obs, batch.action)
        with torch.no_grad():
            q_next = self._call_critic(self.target_value_network_params, next_obs, next_loc)
            y = td_target(batch.reward.unsqueeze(-1), batch.terminated.unsqueeze(-1), q_next, self.gamma)
        loss_actor = -self._call_critic(self._cached_detached_value_params, obs, loc).mean()
        return TensorDict({"loss_actor": loss_actor, "loss_value": distance_loss(q, y, "l2").mean(),
                           "q_agent": q.detach().mean()}, batch_size=[])


# 2. the config dataclass (code_torchrl/algorithms/toy.py, with @register_algorithm there)
@dataclass
class ToyConfig(OffPolicyConfig):
    name: str = "toy"
    critic_width: int = 16

    def check(self) -> None:
        super().check()
        check(self.critic_width > 0, "algo.critic_width", self.critic_width, "> 0")

    def build(self, task: TaskSpec, exploration: ExplorationConfig) -> Learner:
        actor, explore = self.actor_and_exploration(task, exploration)
        critic = AgentCritic(task.n_agents, task.obs_dim, hidden_size=self.critic_width,
                             features=self.critic_input(task))
        return self.learner(actor, explore, ToyLoss(actor, critic, n_agents=task.n_agents, gamma=self.gamma))


# 3. the YAML (conf/algo/toy.yaml)
TOY_YAML = """\
defaults:
  - toy_schema
  - _self_

critic_width: 8
"""

SMALL = ["train.episodes=16", "train.num_envs=8", "train.warmup_episodes=8", "train.eval_every=16",
         "train.eval_episodes=4", "train.checkpoint_every=16", "train.progress=false", "env.max_steps=25",
         "algo.batch_episodes=4"]


@pytest.fixture
def toy(tmp_path):
    """The toy registered and its YAML on the search path; the registry as it was afterwards."""
    register_algorithm(ToyConfig)
    (tmp_path / "conf" / "algo").mkdir(parents=True)
    (tmp_path / "conf" / "algo" / "toy.yaml").write_text(TOY_YAML)
    yield f"hydra.searchpath=[file://{tmp_path / 'conf'}]"
    del ALGORITHMS["toy"]
    del ConfigStore.instance().repo["algo"]["toy_schema.yaml"]


def compose_toy(searchpath: str, *overrides: str):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose("config", overrides=[searchpath, "algo=toy", *overrides])


def test_the_toy_algorithm_composes_trains_and_its_actor_loads(toy, tmp_path):
    cfg = compose_toy(toy, *SMALL, f"run_dir={tmp_path / 'run'}")
    assert cfg.algo.name == "toy" and cfg.algo.critic_width == 8 and cfg.algo.actor_lr == 5e-4  # the shared rate
    trainer = Trainer(cfg)
    summary = trainer.run()
    assert summary["algo"] == "toy" and summary["updates"] > 0
    assert isinstance(trainer.learner.loss, ToyLoss) and trainer.buffer is not None
    assert type(trainer.learner.loss.value_network.features) is type(trainer.learner.actor.features)  # the same input
    actor, saved = load_actor(tmp_path / "run" / "checkpoint.pt", which="last")
    assert saved["algo"]["critic_width"] == 8
    for p, q in zip(actor.parameters(), trainer.learner.actor.parameters()):
        assert torch.equal(p, q)


def test_the_toy_algorithm_refuses_keys_it_does_not_have_and_bad_values(toy):
    with pytest.raises(ConfigCompositionException) as err:
        compose_toy(toy, "algo.num_samples=2")
    assert "Key 'num_samples' not in 'ToyConfig'" in str(err.value.__cause__)
    with pytest.raises(ValueError, match=r"algo.critic_width=0 is invalid; allowed: > 0"):
        validate(compose_toy(toy, "algo.critic_width=0", "run_dir=."))


def test_a_name_is_registered_once(toy):
    @dataclass
    class OtherToy(ToyConfig):
        name: str = "toy"

    with pytest.raises(ValueError, match="algorithm 'toy' is already registered"):
        register_algorithm(OtherToy)
    register_algorithm(ToyConfig)  # the same class again: a re-imported module is no conflict
    assert ALGORITHMS["toy"] is ToyConfig


def test_the_fairness_checks_see_the_toy_as_any_other_algorithm(toy):
    """tests/test_fairness.py iterates over ALGORITHMS: the toy, once registered, is one of them."""
    from test_fairness import critics, feature_config

    cfg = compose_toy(toy, "env=3u2o", "run_dir=.")
    learner = algo_config(cfg.algo).build(TaskSpec.of(make_env(cfg, 1, 0)), ExplorationConfig())
    assert "toy" in ALGORITHMS and feature_config(learner.actor.features)[0] is EgoFrameFeatures
    assert [feature_config(c.features) for c in critics(learner)] == [feature_config(learner.actor.features)]
    assert learner.grad_clip == 10.0 and learner.optimizers["critic"].param_groups[0]["lr"] == 1e-3
