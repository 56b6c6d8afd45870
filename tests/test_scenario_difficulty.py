"""bench/scenario_difficulty.py: presets read as code-train reads them, clear errors, the exploration diagnostic."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

from code_torchrl.config import register_configs

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "scenario_difficulty.py"
spec = importlib.util.spec_from_file_location("scenario_difficulty", SCRIPT)
difficulty = importlib.util.module_from_spec(spec)
spec.loader.exec_module(difficulty)


@pytest.mark.parametrize("name", ["2u1o", "3u2o", "5u3o", "8u4o", "16u8o"])
def test_presets_match_the_training_config(name):
    register_configs()
    with initialize_config_module(config_module="code_torchrl.conf", version_base="1.3"):
        env = compose("config", overrides=[f"env={name}"]).env
    kwargs = difficulty.scenario_kwargs(name)
    assert set(kwargs) == set(env) - {"name"}
    for key, value in kwargs.items():
        assert env[key] == (list(value) if isinstance(value, tuple) else value), key


def test_unknown_scenario_names_the_allowed_forms():
    with pytest.raises(SystemExit,
                       match="scenario '9u9' is invalid; allowed: NxM .* "
                             "or a preset \\(2u1o, 3u2o, 5u3o, 8u4o, 16u8o\\)"):
        difficulty.scenario_kwargs("9u9")


def test_exploration_episodes_shorten_as_the_swarm_grows():
    steps = {name: difficulty.first_episode_metrics(128, 0, "explore", 0.5, **difficulty.scenario_kwargs(name))["steps"]
             for name in ("2u1o", "8u4o")}
    assert steps["8u4o"] < 5 < steps["2u1o"]
    straight = difficulty.first_episode_metrics(128, 0, "straight", **difficulty.scenario_kwargs("2x1"))
    assert straight["collision"] > 0.8


def test_the_shield_lengthens_exploratory_episodes_of_a_large_swarm():
    kwargs = difficulty.scenario_kwargs("8u4o")
    bare = difficulty.first_episode_metrics(64, 0, "explore", 0.5, **kwargs)
    shielded = difficulty.first_episode_metrics(64, 0, "explore", 0.5, 1.0, **kwargs)
    assert shielded["steps"] > 2 * bare["steps"] and shielded["collision"] < bare["collision"]


def test_the_reward_of_exploration_falls_with_the_minimum_over_uavs_and_the_energy_weight():
    kwargs = difficulty.scenario_kwargs("3u2o")
    per_step = {(mode, w): difficulty.first_episode_metrics(64, 0, "explore", 0.5, None, **{**kwargs, "reward": mode,
                                                                                             "r_energy": w})
                for mode in ("ave", "min") for w in (0.5, 2.0)}
    for w in (0.5, 2.0):
        assert per_step["min", w]["reward_per_step"] < per_step["ave", w]["reward_per_step"]
    for mode in ("ave", "min"):
        low, high = per_step[mode, 0.5], per_step[mode, 2.0]
        assert high["reward_per_step"] < low["reward_per_step"] and high["steps"] == low["steps"]
