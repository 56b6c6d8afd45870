"""examples/vmas_navigation.py: CoDeLoss trains on VMAS's navigation through TorchRL's VmasEnv."""

import importlib.util
import math
import warnings
from pathlib import Path

import pytest

pytest.importorskip("vmas", reason="the VMAS example needs the vmas extra: pip install -c constraints.txt -e '.[vmas]'")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "vmas_navigation.py"


def load_example():
    spec = importlib.util.spec_from_file_location("vmas_navigation", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_few_updates_on_vmas_navigation(capsys):
    example = load_example()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = example.main([
            "--agents", "2", "--envs", "8", "--max-steps", "10", "--episodes", "24",
            "--batch-episodes", "8", "--updates-per-iter", "2", "--num-samples", "4", "--seed", "1",
            "--threads", "0",  # leave the test process's thread count alone
        ])
    assert out["episodes"] == 24 and len(out["episode_reward"]) == 3
    assert out["updates"] == 6 and len(out["losses"]) == 3
    for info in out["losses"]:
        assert all(math.isfinite(value) for value in info.values()), info
    assert all(math.isfinite(r) for r in out["episode_reward"])
    assert out["actor_change"] > 0 and out["critic_change"] > 0
    printed = capsys.readouterr().out
    assert printed.count("reward") == 3
