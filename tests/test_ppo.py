"""MAPPO and IPPO (``algo=mappo | ippo``): the loss on collected episodes, GAE, the update budget,
a short training whose checkpoint ``load_actor`` and ``code-eval`` fly, and learning on a tiny task."""
from __future__ import annotations

import math

import pytest
import torch
from hydra import compose, initialize_config_module
from tensordict import TensorDict
from torchrl.collectors import Collector

from code_torchrl.algorithms import ALGORITHMS, ExplorationConfig, TaskSpec, algo_config
from code_torchrl.algorithms.ppo import PPOLearner
from code_torchrl.config import register_configs
from code_torchrl.environment import make_env
from code_torchrl.evaluate import run_evaluation
from code_torchrl.models import GRUActor
from code_torchrl.train import Trainer
from code_torchrl.trained_actor import load_actor

register_configs()
PPO = ["mappo", "ippo"]
SMALL = ["train.episodes=16", "train.num_envs=8", "train.eval_every=16", "train.eval_episodes=4",
         "train.checkpoint_every=16", "train.progress=false", "env.max_steps=25"]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_cfg(run_dir, *overrides: str, config: str = "config"):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose(config, overrides=[f"run_dir={run_dir}", *overrides] if config == "config" else list(overrides))


def build(name: str, *overrides: str, envs: int = 6):
    """``(learner, env with the actor's primer)`` of ``algo=name`` on 2U1O, seeded."""
    cfg = make_cfg(".", "env=2u1o", "env.max_steps=25", f"algo={name}", *overrides)
    torch.manual_seed(0)
    env = make_env(cfg, envs, 0)
    learner = algo_config(cfg.algo).build(TaskSpec.of(env), ExplorationConfig(**cfg.exploration))
    env.append_transform(learner.actor.make_primer())
    return learner, env


def collect(learner, env, episodes: int = 6):
    collector = Collector(env, learner.policy, frames_per_batch=episodes * 8, total_frames=-1, trajs_per_batch=episodes,
                          traj_format="padded")
    try:
        return next(iter(collector))
    finally:
        collector.shutdown()


@pytest.fixture(scope="module", params=PPO)
def collected(request):
    learner, env = build(request.param)
    return request.param, learner, collect(learner, env)


def test_the_loss_on_collected_episodes_gives_finite_gradients_to_actor_and_value(collected):
    name, learner, batch = collected
    out = learner.loss(batch)
    assert {"loss_actor", "loss_value", "entropy", "policy_std", "clip_fraction", "kl_approx"} <= set(out.keys())
    assert all(torch.isfinite(out[key]).all() for key in out.keys())
    (out["loss_actor"] + out["loss_value"]).backward()
    for group, params in learner.parameters.items():
        grads = [p.grad for p in params]
        assert all(g is not None and torch.isfinite(g).all() for g in grads), f"algo={name}: {group}"
        assert any(bool(g.abs().sum() > 0) for g in grads), f"algo={name}: {group} gets no gradient"
    log_std = learner.exploration.log_std
    assert any(p is log_std for p in learner.parameters["actor"]) and log_std.grad is not None
    for params in learner.parameters.values():
        for p in params:
            p.grad = None


def test_the_actor_rolled_over_each_episode_is_the_actor_that_acted(collected):
    """The loss's log-probabilities score the actions of the policy that drew them."""
    _, learner, batch = collected
    mask = batch.get(("collector", "mask"))
    with torch.no_grad():
        loc = learner.loss.actor_loc(batch)
    torch.testing.assert_close(loc[mask], batch.get(("agents", "loc"))[mask], atol=1e-5, rtol=1e-5)


def test_gae_runs_within_each_episode(collected):
    name, learner, batch = collected
    loss = learner.loss
    loss.normalize_batch_advantage = False
    try:
        prepared, stats = loss.prepare(batch)
    finally:
        loss.normalize_batch_advantage = True
    assert math.isfinite(stats["explained_variance"])
    adv = prepared.get(("agents", "advantage"))[..., 0]  # [E, T, n]
    value = prepared.get(("agents", "state_value"))[..., 0]
    with torch.no_grad(), loss.critic_network_params.to_module(loss.critic_network):
        next_value = loss.critic_network(batch["next"].clone(False)).get(("agents", "state_value"))[..., 0]
    reward = batch.get(("next", "agents", "reward"))[..., 0]
    terminated = batch.get(("next", "terminated")).expand_as(reward)
    mask = batch.get(("collector", "mask"))
    gamma, lmbda = loss.value_estimator.gamma, loss.value_estimator.lmbda
    for e in range(batch.shape[0]):
        running = torch.zeros_like(adv[e, 0])
        for t in reversed(range(int(mask[e].sum()))):
            last = t == int(mask[e].sum()) - 1
            delta = reward[e, t] + gamma * next_value[e, t] * (~terminated[e, t]) - value[e, t]
            running = delta + (0.0 if last else gamma * lmbda) * running
            torch.testing.assert_close(adv[e, t], running, atol=1e-4, rtol=1e-4, msg=f"algo={name} episode {e} t={t}")
    if name == "mappo":  # one team value, the same advantage for every UAV
        assert torch.equal(adv[..., :1].expand_as(adv), adv)
    with torch.no_grad():
        standard = loss.prepare(batch)[0].get(("agents", "advantage"))[mask]
    assert abs(float(standard.mean())) < 1e-5 and abs(float(standard.std(unbiased=False)) - 1) < 1e-4


@pytest.mark.parametrize("per_episode, epochs, steps", [(1.0, 4, 8), (0.5, 4, 4), (2.0, 4, 16), (0.0, 4, 0)])
def test_a_fresh_batch_gets_the_shared_budget_in_epochs_of_minibatches(per_episode, epochs, steps):
    learner, env = build("mappo", f"algo.updates_per_episode={per_episode}", f"algo.epochs={epochs}", envs=8)
    assert isinstance(learner, PPOLearner) and learner.epochs == epochs
    seen = []
    update = learner.update
    learner.update = lambda batch, groups=None: (seen.append(batch.shape[0]), update(batch, groups))[1]
    info, taken = learner.update_on_policy(collect(learner, env, episodes=8))
    assert taken == {"actor": steps, "critic": steps} and len(seen) == steps
    chunks = min(8, math.ceil(steps / epochs)) if steps else 1
    assert sum(seen[:chunks]) == (8 if steps else 0)  # a pass visits every episode once
    for group in ("actor", "critic"):
        assert {int(s["step"]) for s in learner.optimizers[group].state.values()} <= {steps}
    if steps:
        assert {"explained_variance", "grad_norm_actor", "grad_norm_critic", "clip_fraction"} <= set(info)


@pytest.mark.parametrize("key, value, allowed", [
    ("clip_epsilon", 1.5, r"\(0, 1\)"), ("gae_lambda", -0.1, r"\[0, 1\]"), ("epochs", 0, "an int >= 1"),
    ("entropy_coef", -1.0, ">= 0"), ("value_coef", 0.0, "> 0"), ("init_std", 0.0, "> 0"),
])
@pytest.mark.parametrize("name", PPO)
def test_bad_settings_are_refused_in_one_line(name, key, value, allowed):
    with pytest.raises(ValueError, match=rf"^algo.{key}={value!r} is invalid; allowed: {allowed}$"):
        ALGORITHMS[name](**{key: value}).check()


@pytest.mark.parametrize("name", PPO)
def test_a_short_training_writes_a_checkpoint_that_load_actor_and_code_eval_fly(tmp_path, name):
    trainer = Trainer(make_cfg(tmp_path / "run", "env=2u1o", f"algo={name}", *SMALL))
    summary = trainer.run()
    assert summary["episodes"] == 16 and trainer.buffer is None
    assert summary["gradient_steps"] == {"actor": 16, "critic": 16} and summary["updates"] == 16
    assert all(math.isfinite(v) for v in summary["eval"].values())
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    actor, config = load_actor(checkpoint, which="last")
    assert type(actor) is GRUActor and config["algo"]["name"] == name
    for key, value in trainer.learner.actor.state_dict().items():
        assert torch.equal(actor.state_dict()[key], value), key
    cfg = make_cfg(None, f"out_dir={tmp_path / 'eval'}", "progress=false", "env=2u1o", f"policies=[{checkpoint}]",
                   "episodes=2", config="eval")
    result = run_evaluation(cfg)["results"][f"{name}:{checkpoint}"]
    assert 0.0 <= result["success_rate"] <= 1.0


def test_a_resumed_run_continues_with_its_learned_spread(tmp_path):
    first = Trainer(make_cfg(tmp_path, "env=2u1o", "algo=mappo", *SMALL, "train.episodes=8"))
    first.run()
    second = Trainer(make_cfg(tmp_path, "env=2u1o", "algo=mappo", *SMALL, "train.resume=true"))
    assert torch.equal(second.learner.exploration.log_std, first.learner.exploration.log_std)
    assert second.run()["gradient_steps"] == {"actor": 16, "critic": 16}


def bandit_batch(learner, episodes: int, task: TaskSpec) -> TensorDict:
    """One-step episodes of a contextual bandit: every UAV earns the team reward ``-(mean action + 0.5)^2``."""
    n, S = task.n_agents, task.state_dim
    obs = torch.randn(episodes, 1, n, *task.obs_shape)
    td = TensorDict({("agents", "observation"): obs, "is_init": torch.ones(episodes, 1, 1, dtype=torch.bool),
                     "state": torch.randn(episodes, 1, S)}, batch_size=[episodes, 1])
    with torch.no_grad():
        td = learner.policy(td)
    reward = -(td.get(("agents", "action")).clamp(-1, 1).mean(-2, keepdim=True) + 0.5).pow(2)
    done = torch.ones(episodes, 1, 1, dtype=torch.bool)
    td.set("next", TensorDict({("agents", "observation"): torch.randn_like(obs), "state": torch.randn(episodes, 1, S),
                               ("agents", "reward"): reward.expand(episodes, 1, n, 1), "done": done,
                               "terminated": done}, batch_size=[episodes, 1]))
    td.set(("collector", "mask"), torch.ones(episodes, 1, dtype=torch.bool))
    return td


@pytest.mark.parametrize("name", PPO)
def test_it_learns_a_tiny_bandit(name):
    """The team earns most when the UAVs' mean heading change is -0.5: the policy's mean moves there."""
    learner, env = build(name, "algo.updates_per_episode=0.25", "algo.init_std=0.3")
    task = TaskSpec.of(env)
    torch.manual_seed(0)
    probe = bandit_batch(learner, 64, task)

    def mean_loc() -> float:
        with torch.no_grad():
            return float(learner.loss.actor_loc(probe).mean())

    before = mean_loc()
    for _ in range(40):
        learner.update_on_policy(bandit_batch(learner, 64, task))
    assert abs(before + 0.5) > 0.4 and abs(mean_loc() + 0.5) < 0.1, (before, mean_loc())


def test_the_same_seed_trains_the_same_policy(tmp_path):
    runs, summaries = [], []
    for run in "ab":  # one after the other: a run draws from the global torch RNG its Trainer seeded
        runs.append(Trainer(make_cfg(tmp_path / run, "env=2u1o", "algo=ippo", *SMALL, "train.episodes=8")))
        summaries.append(runs[-1].run())
    assert summaries[0]["eval"] == summaries[1]["eval"]
    a, b = ([*run.learner.parameters["actor"], *run.learner.parameters["critic"]] for run in runs)
    assert all(torch.equal(p, q) for p, q in zip(a, b))
