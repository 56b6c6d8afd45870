"""The set critic (``algo.critic_encoder=set``): weights independent of the swarm size, values permuted
with the agents, the mask bit read, a CoDe update with finite gradients, checkpoints, a short training;
and the default flat critic drawn exactly as before the option existed."""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module

from code_torchrl.algorithms import ALGORITHMS, ExplorationConfig, TaskSpec
from code_torchrl.checkpoint import load_checkpoint, save_checkpoint
from code_torchrl.config import register_configs
from code_torchrl.environment import make_env
from code_torchrl.errors import ConfigError
from code_torchrl.models import CentralCritic, CriticEnsemble, EgoFrameFeatures, SetCritic
from code_torchrl.train import train
from code_torchrl.trained_actor import load_learner

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _bench import load_bench  # noqa: E402
from _checkpoints import state_digest, write_untrained_checkpoint  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread", "seeded_quiet_losses")

TOL = 1e-5  # the pooled mean over the agents summed in another order; measured max |difference| ~ 1e-8


def _task(env: str = "3u2o") -> TaskSpec:
    register_configs()
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfg = compose("config", overrides=[f"env={env}", "run_dir=."])
    return TaskSpec.of(make_env(cfg, 1, 0))


@pytest.fixture(scope="module")
def task() -> TaskSpec:
    return _task()


def _critic(task: TaskSpec, **options) -> SetCritic:
    cfg = ALGORITHMS["code"](critic_encoder="set", twin_critic=False, **options)
    cfg.check()
    return cfg.critic(task)


def _inputs(task: TaskSpec, batch: int = 16, seed: int = 0):
    """Swarm states and observations from resets of the env (a real state layout, so the step margins
    mean something), and random actions in the box."""
    register_configs()
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfg = compose("config", overrides=[f"env={'5u3o' if task.n_agents == 5 else '3u2o'}", "run_dir=."])
    td = make_env(cfg, batch, seed).reset()
    obs = td["agents", "observation"]  # [B, n, V, 4, 2]
    g = torch.Generator().manual_seed(seed)
    action = torch.rand(batch, task.n_agents, generator=g) * 2 - 1
    return td["state"], obs, action


def _permute_state(state: torch.Tensor, order: list[int]) -> torch.Tensor:
    """The global state of the same world with the UAVs renumbered (positions, velocities, targets)."""
    n = len(order)
    uavs = state[..., : 6 * n].unflatten(-1, (3, n, 2))[..., order, :]
    return torch.cat([uavs.flatten(-3), state[..., 6 * n:]], -1)


@pytest.mark.parametrize("margins", [False, True])
def test_permuting_the_agents_permutes_their_values(task, margins):
    critic = _critic(task, critic_margins=margins)
    state, obs, action = _inputs(task)
    mask = torch.ones_like(action)
    mask[::3, 1] = 0.0
    with torch.no_grad():
        ref = critic.agent_values(state, obs.flatten(-4), action, mask)  # [B, n]
        for order in ([1, 2, 0], [2, 0, 1], [0, 2, 1]):
            # each UAV's own array lists the others in index order; the set encoder ignores that order
            got = critic.agent_values(_permute_state(state, order), obs[:, order].flatten(-4), action[:, order],
                                      mask[:, order])
            torch.testing.assert_close(got, ref[:, order], atol=TOL, rtol=0)
            torch.testing.assert_close(critic(_permute_state(state, order), obs[:, order].flatten(-4),
                                              action[:, order], mask[:, order]),
                                       ref.mean(-1, keepdim=True), atol=TOL, rtol=0)
    assert ref.std(-1).min() > 0  # the agents are valued apart (not one number copied n times)


def test_the_mask_bit_matters_and_a_masked_action_does_not(task):
    critic = _critic(task, critic_margins=True)
    state, obs, action = _inputs(task)
    joint = obs.flatten(-4)
    mask = torch.ones_like(action)
    mask[:, 1] = 0.0
    with torch.no_grad():
        zero_action = action.clone()
        zero_action[:, 1] = 0.0
        present = critic(state, joint, zero_action, torch.ones_like(action))
        masked = critic(state, joint, zero_action, mask)
        assert (present - masked).abs().min() > 1e-6  # action 0 ("straight ahead") is not "unknown"
        other = action.clone()
        other[:, 1] = -action[:, 1]
        assert torch.equal(critic(state, joint, action, mask), critic(state, joint, other, mask))
        assert torch.equal(critic(state, joint, action), critic(state, joint, action, torch.ones_like(action)))


def test_parameters_do_not_depend_on_the_swarm(task):
    large_task = _task("5u3o")
    small, large = _critic(task), _critic(large_task)
    assert small.clock and large.clock  # the mission objective's state ends with the clock
    shapes = {k: v.shape for k, v in small.state_dict().items()}
    assert shapes == {k: v.shape for k, v in large.state_dict().items()}
    assert sum(p.numel() for p in small.parameters()) == sum(p.numel() for p in large.parameters())
    large.load_state_dict(small.state_dict())  # a 3U2O critic values 5U3O
    state, obs, action = _inputs(large_task, batch=4)
    with torch.no_grad():
        assert torch.isfinite(large(state, obs.flatten(-4), action)).all()
    flat = [ALGORITHMS["code"](twin_critic=False).critic(t) for t in (task, large_task)]
    assert sum(p.numel() for p in flat[0].parameters()) != sum(p.numel() for p in flat[1].parameters())


@pytest.mark.parametrize("margins", [False, True])
def test_a_code_update_with_the_set_critic_has_finite_gradients(task, margins):
    cfg = ALGORITHMS["code"](actor_encoder="set", critic_encoder="set", critic_margins=margins, baseline_every=1,
                             mask_dropout=0.3)
    cfg.check()
    learner = cfg.build(task, ExplorationConfig())
    loss = learner.loss
    assert isinstance(loss.value_network, CriticEnsemble) and loss.n_critics == 2  # TD3's twin critics
    assert all(isinstance(c, SetCritic) for c in loss.value_network.members)
    batch = load_bench("loss_step").synthetic_batch(3, 6, task.n_agents, task.obs_shape[0], task.state_dim,
                                                    torch.device("cpu"))
    out = loss(batch)
    assert all(torch.isfinite(out[key]) for key in ("loss_actor", "loss_value", "baseline", "advantage_std"))
    (out["loss_actor"] + out["loss_value"]).backward()
    grads = [p.grad for p in loss.parameters() if p.requires_grad]
    assert grads and all(g is None or torch.isfinite(g).all() for g in grads)
    assert loss.value_network_params["members", "0", "phi_in", "weight"].grad.abs().sum() > 0
    assert loss.value_network_params["members", "1", "joint", "weight"].grad.abs().sum() > 0
    info = learner.update(batch, ("actor", "critic"))  # the optimiser step and the soft target update
    assert all(torch.isfinite(torch.as_tensor(v)).all() for v in info.values())


def test_bad_settings_are_one_line_errors(task):
    with pytest.raises(ConfigError, match=r"^algo.critic_encoder='deep' is invalid; allowed: flat \| set$"):
        ALGORITHMS["code"](critic_encoder="deep").check()
    with pytest.raises(ConfigError,
                       match=r"^algo.critic_features='raw' is invalid; allowed: ego with algo.critic_encoder=set"):
        ALGORITHMS["maddpg"](critic_encoder="set", critic_features="raw").check()
    with pytest.raises(ValueError, match=r"^state_dim=30 is invalid for 3 UAVs and 2 obstacles; allowed: 0, 26 or 27"):
        SetCritic(3, (5, 4, 2), 2, 30)
    assert "critic_encoder" not in {f.name for f in dataclasses.fields(ALGORITHMS["vdn"])}


def test_checkpoint_round_trip_and_old_configs_load_flat(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "set" / "checkpoint.pt", "3u2o",
                                      overrides=("algo.critic_encoder=set", "algo.actor_encoder=set"))
    learner, cfg, state = load_learner(ckpt)
    assert cfg.algo.critic_encoder == "set"
    assert all(isinstance(c, SetCritic) for c in learner.loss.value_network.members)
    saved = state["learner"]["loss"]
    assert all(torch.equal(v, saved[k]) for k, v in learner.loss.state_dict().items() if k in saved)

    old = write_untrained_checkpoint(tmp_path / "old" / "checkpoint.pt", "3u2o")
    state = load_checkpoint(old)
    del state["config"]["algo"]["critic_encoder"]  # saved before the option existed
    save_checkpoint(old, state)
    learner, cfg, _ = load_learner(old)
    assert cfg.algo.critic_encoder == "flat"
    assert all(isinstance(c, CentralCritic) for c in learner.loss.value_network.members)


def test_a_short_training_with_set_actor_and_set_critic(tmp_path):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        cfg = compose("config", overrides=["env=2u1o", "algo.actor_encoder=set", "algo.critic_encoder=set",
                                           f"run_dir={tmp_path}", "train.progress=false", "train.episodes=32",
                                           "train.num_envs=8", "train.warmup_episodes=8", "train.eval_every=32",
                                           "train.eval_episodes=8", "algo.batch_episodes=4", "env.max_steps=30"])
    summary = train(cfg)
    assert summary["episodes"] >= 32 and summary["updates"] > 0
    learner, cfg, _ = load_learner(tmp_path / "checkpoint.pt")
    assert cfg.algo.critic_encoder == "set" and isinstance(learner.loss.value_network.members[0], SetCritic)


# ------------------------------------------------------------- the default stays as it was
# recorded with the code before algo.critic_encoder existed (3U2O task, torch.manual_seed(0)): the critic of
# cfg.critic(task), the next draw after it; the CoDe learner and the next draw after it
FLAT = {
    ("code", True): ("ecdb4d49cf4dae6f", 0.9850862622261047, "677b01f97e4a8240", 0.35026729106903076),
    ("maddpg", False): ("a7672c0e3d3f6e6a", 0.9597361087799072, "655d066216a09f44", 0.024086952209472656),
}


@pytest.mark.parametrize("name, twin", sorted(FLAT))
def test_the_default_flat_critic_draws_what_it_drew_before(name, twin):
    task = TaskSpec(n_agents=3, obs_shape=(5, 4, 2), state_dim=27, n_obstacles=2)
    cfg = ALGORITHMS[name](twin_critic=twin)
    assert cfg.critic_encoder == "flat"
    critic_digest, critic_draw, learner_digest, learner_draw = FLAT[name, twin]
    torch.manual_seed(0)
    critic = cfg.critic(task)
    assert (state_digest(critic.state_dict()), torch.rand(1).item()) == (critic_digest, critic_draw)
    torch.manual_seed(0)
    assert (state_digest(cfg.build(task, ExplorationConfig()).state_dict()["loss"]), torch.rand(1).item()) == (
        learner_digest, learner_draw)
    torch.manual_seed(0)  # the code path before the option: the critic built by hand, same outputs
    by_hand = CentralCritic(3, 40, 27, features=EgoFrameFeatures((5, 4, 2)))
    one = critic.members[0] if twin else critic
    assert list(by_hand.state_dict()) == list(one.state_dict())
    state, obs, action = torch.randn(8, 27), torch.randn(8, 120), torch.rand(8, 3) * 2 - 1
    with torch.no_grad():
        assert torch.equal(by_hand(state, obs, action), one(state, obs, action))
