"""Every registered algorithm is compared on the same terms, and ``tuning=legacy`` restores the earlier ones.

The checks iterate over ``ALGORITHMS``, so an algorithm added later is covered without a
line here: its actor and every critic read the same per-agent features, its optimisers get
the shared learning rates and gradient clip, unless its config names an exception in
``tuning_exceptions``.
"""
from __future__ import annotations

import dataclasses

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf
from torch import nn

from _bench import load_bench
from code_torchrl.algorithms import ALGORITHMS, AlgoConfig, ExplorationConfig, TaskSpec, algo_config
from code_torchrl.config import config_diff, register_configs
from code_torchrl.environment import make_env
from code_torchrl.models import FEATURES, BranchCritic, SetCritic, SetEncoder

register_configs()
NAMES = sorted(ALGORITHMS)
SHARED = {f.name: f.default for f in dataclasses.fields(AlgoConfig)
          if f.name in ("actor_lr", "critic_lr", "grad_clip", "updates_per_episode", "features")}


def compose_cfg(*overrides: str):
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose("config", overrides=["env=3u2o", "run_dir=.", *overrides])


@pytest.fixture(scope="module")
def task() -> TaskSpec:
    return TaskSpec.of(make_env(compose_cfg(), 1, 0))


def build(name: str, task: TaskSpec, *overrides: str):
    cfg = compose_cfg(f"algo={name}", *overrides)
    return algo_config(cfg.algo), algo_config(cfg.algo).build(task, ExplorationConfig(**cfg.exploration))


def critics(learner) -> list[nn.Module]:
    """Every critic network of the learner's loss (the members of twin critics)."""
    found = [m for m in learner.loss.value_network.modules() if isinstance(m, (BranchCritic, SetCritic))]
    return found or [learner.loss.value_network]


def feature_config(module: nn.Module | None) -> tuple:
    """What a feature map computes: its class and its settings (``None``: the raw array)."""
    if module is None:
        return (None,)
    settings = {k: v for k, v in vars(module).items() if not k.startswith("_") and not isinstance(v, nn.Module)}
    return type(module), sorted(settings.items())


@pytest.mark.parametrize("features", list(FEATURES))
@pytest.mark.parametrize("name", NAMES)
def test_the_actor_and_every_critic_read_the_same_features(name, features, task):
    algo, learner = build(name, task, f"algo.features={features}")
    assert algo.actor_features == algo.critic_features == features
    expected = feature_config(None if FEATURES[features] is None else FEATURES[features](task.obs_shape))
    assert feature_config(learner.actor.features) == expected, f"algo={name}: the actor"
    for critic in critics(learner):
        assert hasattr(critic, "features"), (f"algo={name}: {type(critic).__name__} has no `features`; build it with "
                                             "features=self.critic_input(task)")
        assert feature_config(critic.features) == expected, f"algo={name}: {type(critic).__name__}"


SET_NAMES = [name for name in NAMES
             if {"actor_encoder", "critic_encoder"} <= {f.name for f in dataclasses.fields(ALGORITHMS[name])}]


@pytest.mark.parametrize("name", SET_NAMES)
def test_set_encoders_read_the_rows_the_same_way_in_the_actor_and_every_critic(name, task):
    _, learner = build(name, task, "algo.actor_encoder=set", "algo.critic_encoder=set")
    assert isinstance(learner.actor.features, SetEncoder)
    found = critics(learner)
    assert found and all(isinstance(c, SetCritic) for c in found), f"algo={name}: {[type(c).__name__ for c in found]}"
    for critic in found:
        assert feature_config(critic.features) == feature_config(learner.actor.features), f"algo={name}"


@pytest.mark.parametrize("name", NAMES)
def test_the_loss_puts_every_observation_through_the_features(name, task):
    """Not only built with them: in a loss step every critic maps each agent's observation first."""
    _, learner = build(name, task)
    modules = {"actor": learner.actor.features, **{f"critic {i}": c.features for i, c in enumerate(critics(learner))}}
    assert None not in modules.values(), f"algo={name}: no features in {[k for k, m in modules.items() if m is None]}"
    widths: dict[str, set[int]] = {key: set() for key in modules}
    for key, module in modules.items():
        module.register_forward_hook(lambda m, args, out, key=key: widths[key].add(out.shape[-1]))
    V, S = task.obs_shape[0], task.state_dim
    learner.loss(load_bench("loss_step").synthetic_batch(2, 5, task.n_agents, V, S, torch.device("cpu")))
    for key, seen in widths.items():
        assert seen == {learner.actor.features.out_dim}, f"algo={name}: {key} features gave widths {seen}"


@pytest.mark.parametrize("name", NAMES)
def test_every_algorithm_has_the_shared_learning_rates_clip_and_update_budget(name, task):
    algo, learner = build(name, task)
    exceptions = type(algo).tuning_exceptions
    for key, value in SHARED.items():
        if key not in exceptions:
            assert getattr(algo, key) == value, f"algo={name}: algo.{key}={getattr(algo, key)!r}, shared {value!r}"
    if "grad_clip" not in exceptions:
        assert learner.grad_clip == SHARED["grad_clip"]
    for group in ("actor", "critic"):
        if f"{group}_lr" not in exceptions:
            assert [g["lr"] for g in learner.optimizers[group].param_groups] == [SHARED[f"{group}_lr"]]
    if learner.on_policy:
        assert learner.updates_per_episode == SHARED["updates_per_episode"]


def test_an_exception_to_the_shared_tuning_must_say_why():
    for name, cls in ALGORITHMS.items():
        for key, reason in cls.tuning_exceptions.items():
            assert key in {f.name for f in dataclasses.fields(cls)} and len(reason) > 20, (name, key)


#: the algo nodes of the earlier comparison (+experiment=table1 before the shared tuning), as its runs saved them
OLD = {
    "vdn": {"actor_lr": 1e-3, "critic_lr": 1e-3, "grad_clip": 0.5, "action_penalty": 1e-3},
    "iql": {"actor_lr": 1e-3, "critic_lr": 1e-3, "grad_clip": 0.5, "action_penalty": 1e-3},
    "shapley": {"actor_lr": 1e-4, "critic_lr": 5e-4, "grad_clip": 10.0, "action_penalty": 0.0, "num_permutations": 5,
                "exact_shapley": False},
    "coma": {"actor_lr": 5e-4, "critic_lr": 5e-4, "grad_clip": 10.0, "n_bins": 11, "td_lambda": 0.8,
             "target_update_every": 5, "entropy_coef": 0.0},
}
OFF_POLICY = {"tau": 0.01, "batch_episodes": 32, "updates_per_episode": 1.0, "buffer_episodes": 5000}


@pytest.mark.parametrize("name", sorted(OLD))
def test_legacy_tuning_is_the_earlier_configuration_exactly(name):
    cfg = compose_cfg(f"algo={name}", "tuning=legacy", "+experiment=table1")
    old = {"name": name, "gamma": 0.99, "hidden": 32, "actor_features": "ego", "critic_hidden": 256, **OLD[name],
           **({} if name == "coma" else OFF_POLICY)}
    saved = OmegaConf.to_container(cfg, resolve=True)
    saved["algo"] = old  # what a run of the earlier code saved: no key it did not have
    assert config_diff(saved, cfg) == []
    algo = algo_config(cfg.algo)
    assert algo.critic_features == "raw" and algo.actor_features == "ego"
    if name == "coma":
        assert algo.updates_per_episode * cfg.train.num_envs == 1  # one update per collected batch
        assert cfg.train.num_envs == 8 and cfg.exploration.eps_start == 0.5 and cfg.exploration.eps_end == 0.01


@pytest.mark.parametrize("name", ["code", "naive_default", "maddpg"])
def test_legacy_tuning_leaves_the_joint_critic_learners_as_they_were(name):
    assert config_diff(OmegaConf.to_container(compose_cfg(f"algo={name}"), resolve=True),
                       compose_cfg(f"algo={name}", "tuning=legacy")) == []


def test_a_run_saved_before_the_shared_tuning_is_not_taken_for_a_shared_one():
    cfg = compose_cfg("algo=vdn")
    saved = OmegaConf.to_container(compose_cfg("algo=vdn", "tuning=legacy"), resolve=True)
    for key in ("features", "critic_features"):
        del saved["algo"][key]
    assert "algo.critic_features: 'raw' -> 'ego'" in config_diff(saved, cfg)


def test_a_shared_setting_overrides_like_any_key():
    algo = algo_config(compose_cfg("algo=vdn", "algo.grad_clip=0.5", "algo.critic_features=raw").algo)
    assert (algo.grad_clip, algo.features, algo.actor_features, algo.critic_features) == (0.5, "ego", "ego", "raw")


def test_a_config_built_in_python_follows_its_features():
    assert ALGORITHMS["vdn"](features="raw").critic_features == "raw"
    assert ALGORITHMS["code"](features="raw", actor_features="ego").actor_features == "ego"


@pytest.mark.parametrize("key", ["features", "actor_features", "critic_features"])
def test_unknown_features_are_refused_in_one_line(key):
    with pytest.raises(ValueError, match=rf"^algo.{key}='polar' is invalid; allowed: raw \| ego \| ego_approach$"):
        ALGORITHMS["shapley"](**{key: "polar"}).check()


@pytest.mark.parametrize("n, m, exact", [(1, 5, True), (2, 5, True), (3, 5, True), (4, 5, False), (5, 5, False),
                                         (4, 8, True), (3, 3, False)])
def test_shapley_is_exact_where_that_takes_no_more_critic_rows_than_sampling(n, m, exact):
    assert ALGORITHMS["shapley"](num_permutations=m).exact(n) is exact
    assert n * 2 ** (n - 1) <= n * m if exact else n * 2 ** (n - 1) > n * m
    for chosen in (True, False):
        assert ALGORITHMS["shapley"](num_permutations=m, exact_shapley=chosen).exact(n) is chosen


def test_shapley_learners_on_3u2o_and_5u3o(task):
    _, learner = build("shapley", task)
    assert learner.loss.exact
    large = dataclasses.replace(task, n_agents=5, obs_shape=(8, 4, 2), n_obstacles=3)
    assert not algo_config(compose_cfg("algo=shapley").algo).build(large, ExplorationConfig()).loss.exact
    assert not build("shapley", task, "tuning=legacy")[1].loss.exact


def test_exact_shapley_values_are_the_mean_over_every_ordering(task):
    """The exact coalitions weigh each marginal contribution as all n! orderings together do."""
    import itertools

    from code_torchrl.losses.shapley import exact_coalitions, permutation_coalitions

    torch.manual_seed(0)
    _, learner = build("shapley", task)
    loss = learner.loss
    n, N = task.n_agents, 6
    state, obs = torch.randn(N, task.state_dim), torch.randn(N, n * task.obs_dim)
    action = torch.rand(N, n) * 2 - 1
    perms = torch.tensor(list(itertools.permutations(range(n))))
    every = (permutation_coalitions(perms), torch.full((len(perms), n), 1.0 / len(perms)))
    with torch.no_grad():
        exact = loss.shapley_values(loss.value_network_params, state, obs, action, exact_coalitions(n))
        mean = loss.shapley_values(loss.value_network_params, state, obs, action, every)
    torch.testing.assert_close(exact, mean)


def synthetic_batch(task: TaskSpec, episodes: int = 2, steps: int = 5):
    return load_bench("loss_step").synthetic_batch(episodes, steps, task.n_agents, task.obs_shape[0], task.state_dim,
                                                   torch.device("cpu"))


def test_a_critic_only_update_leaves_the_actor_alone(task):
    _, learner = build("coma", task)
    before = {group: [p.detach().clone() for p in params] for group, params in learner.parameters.items()}
    info = learner.update(synthetic_batch(task), ("critic",))
    assert "grad_norm_critic" in info and "grad_norm_actor" not in info
    assert all(torch.equal(a, p) for a, p in zip(before["actor"], learner.parameters["actor"]))
    assert not all(torch.equal(a, p) for a, p in zip(before["critic"], learner.parameters["critic"]))
    assert not learner.optimizers["actor"].state
    with pytest.raises(ValueError, match=r"^groups=\['mixer'\] is invalid; allowed: actor \| critic$"):
        learner.update(synthetic_batch(task), ("mixer",))


@pytest.mark.parametrize("per_episode, actor_updates, steps", [
    (1.0, 1, {"actor": 1, "critic": 4}), (0.125, 1, {"actor": 1, "critic": 1}), (0.5, 3, {"actor": 2, "critic": 2}),
    (0.0, 1, {"actor": 0, "critic": 0}),
])
def test_coma_passes_over_a_fresh_batch(task, per_episode, actor_updates, steps):
    _, learner = build("coma", task, f"algo.updates_per_episode={per_episode}", f"algo.actor_updates={actor_updates}")
    info, taken = learner.update_on_policy(synthetic_batch(task, episodes=4))
    assert taken == steps and bool(info) == bool(steps["critic"])
    for group, count in steps.items():
        assert {int(s["step"]) for s in learner.optimizers[group].state.values()} <= {count}
        assert bool(learner.optimizers[group].state) == bool(count)
