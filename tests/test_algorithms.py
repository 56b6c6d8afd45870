"""Every algorithm of the comparison trains through the application on every scenario and reward."""
from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from code_torchrl.algorithms import ALGORITHMS, OffPolicyConfig
from code_torchrl.train import Trainer

SMALL = [
    "train.episodes=16", "train.num_envs=8", "train.warmup_episodes=8", "train.eval_every=16",
    "train.eval_episodes=4", "train.checkpoint_every=16", "train.progress=false", "env.max_steps=25",
]
COMPARED = ["naive_default", "maddpg", "matd3", "vdn", "iql", "shapley", "coma"]


def make_cfg(run_dir, *overrides: str, small=True):
    algo = next((o.split("=")[1] for o in overrides if o.startswith("algo=")), "code")
    own = []  # the small-run settings the chosen algorithm has
    if small and issubclass(ALGORITHMS[algo], OffPolicyConfig):
        own.append("algo.batch_episodes=4")
    if small and hasattr(ALGORITHMS[algo], "num_samples"):
        own.append("algo.num_samples=2")
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        return compose("config", overrides=[*(SMALL if small else []), *own, f"run_dir={run_dir}", *overrides])


def test_every_configured_algorithm_is_registered_with_its_own_config():
    for name in ("code", "naive_default", "maddpg", "matd3", "vdn", "iql", "shapley", "coma"):
        cfg = make_cfg(".", f"algo={name}", small=False)
        assert cfg.algo.name == name and OmegaConf.get_type(cfg.algo) is ALGORITHMS[name]


@pytest.mark.parametrize("algo, key", [("vdn", "n_bins"), ("coma", "tau"), ("maddpg", "num_samples"),
                                       ("iql", "twin_critic")])
def test_a_key_the_algorithm_lacks_is_rejected_at_composition(algo, key):
    with pytest.raises(ConfigCompositionException) as err:
        make_cfg(".", f"algo={algo}", f"algo.{key}=1", small=False)
    assert f"Key '{key}' not in '{ALGORITHMS[algo].__name__}'" in str(err.value.__cause__)


def test_algorithm_configs_keep_the_shared_budget():
    base = make_cfg(".", small=False)
    for algo in COMPARED:
        cfg = make_cfg(".", f"algo={algo}", small=False)
        assert cfg.algo.name == algo
        assert cfg.env == base.env and cfg.train.episodes == base.train.episodes and cfg.reward == base.reward
    coma = make_cfg(".", "algo=coma", small=False)
    assert coma.train.num_envs == 8 and coma.algo.n_bins == 11 and coma.algo.td_lambda == 0.8
    assert make_cfg(".", "algo=shapley", small=False).algo.num_permutations == 5


SCENARIOS = [
    ("2u1o", "ave"), ("2u1o", "min"), ("3u2o", "ave"),
    pytest.param("3u2o", "min", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("env, reward", SCENARIOS)
@pytest.mark.parametrize("algo", COMPARED)
def test_algorithm_trains_without_nan(tmp_path, algo, env, reward):
    trainer = Trainer(make_cfg(tmp_path, f"algo={algo}", f"env={env}", f"reward={reward}"))
    summary = trainer.run()
    assert summary["episodes"] >= 16 and summary["updates"] > 0
    assert math.isfinite(summary["train_last100_reward_mean"])
    assert all(math.isfinite(v) for v in summary["eval"].values())
    for name, params in trainer.learner.parameters.items():
        assert all(torch.isfinite(p).all() for p in params), name
    if trainer.learner.on_policy:  # each collected batch right away, no replay: one critic step per episode
        assert trainer.buffer is None and summary["updates"] == summary["episodes"]
        assert summary["gradient_steps"] == {"actor": summary["episodes"] // 8, "critic": summary["episodes"]}
    else:
        delay = trainer.learner.policy_delay  # the actor steps on every delay-th critic step (MATD3: 2)
        assert summary["gradient_steps"] == {"actor": summary["updates"] // delay, "critic": summary["updates"]}
    assert (tmp_path / "checkpoint.pt").is_file()


def test_on_policy_run_resumes(tmp_path):
    first = Trainer(make_cfg(tmp_path, "algo=coma", "train.episodes=8")).run()
    second = Trainer(make_cfg(tmp_path, "algo=coma", "train.resume=true")).run()
    assert second["episodes"] == 16 and second["updates"] == first["updates"] + 8
    assert second["gradient_steps"] == {"actor": first["gradient_steps"]["actor"] + 1, "critic": second["updates"]}


@pytest.mark.parametrize("tuning, actor, critic", [("shared", 2, 16), ("legacy", 2, 2)])
def test_coma_takes_its_critic_steps_per_episode_and_one_actor_step_per_batch(tmp_path, tuning, actor, critic):
    trainer = Trainer(make_cfg(tmp_path, "algo=coma", f"tuning={tuning}"))
    summary = trainer.run()
    assert summary["gradient_steps"] == {"actor": actor, "critic": critic}
    for group, steps in summary["gradient_steps"].items():  # Adam's own count of its steps
        assert {int(s["step"]) for s in trainer.learner.optimizers[group].state.values()} == {steps}



def test_help_lists_the_algorithms_not_their_schemas(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "code_torchrl.train", "--help"], capture_output=True, text=True,
                          cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "algo: code, coma, ippo, iql, maddpg, mappo, matd3, naive_default, shapley, vdn" in proc.stdout
    assert "_schema" not in proc.stdout and "learner: paper, td3" in proc.stdout
