"""bench/critic_calibration.py: the critic's Q beside the returns the episodes paid."""
from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _checkpoints import write_untrained_checkpoint  # noqa: E402

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "critic_calibration.py"
spec = importlib.util.spec_from_file_location("critic_calibration", SCRIPT)
calib = importlib.util.module_from_spec(spec)
spec.loader.exec_module(calib)


def test_returns_are_discounted_to_each_episode_end():
    reward = torch.tensor([[1.0, 2.0, -10.0, 99.0]])
    valid = torch.tensor([[True, True, True, False]])
    out = calib._discounted_returns(reward, valid, 0.5)
    torch.testing.assert_close(out, torch.tensor([[1.0 + 0.5 * 2.0 + 0.25 * -10.0, 2.0 - 5.0, -10.0, 0.0]]))


def test_an_untrained_swarm_reports_its_collisions(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "checkpoint.pt", env="3u2o")
    report = calib.calibration(str(ckpt), episodes=16, seed=5, lookback=2)
    assert set(report) == {*calib.OUTCOMES, "avoidable"}
    assert sum(report[name][0]["count"] for name in calib.OUTCOMES) == 16  # every episode ends one way
    collided = report["collision"][0]
    assert collided["count"] > 0 and math.isfinite(collided["q"])
    assert collided["return"] < -5.0  # the collision step pays r_collide
    avoid = report["avoidable"][0]
    assert avoid["count"] == collided["count"] and 0 < avoid["avoidable"] <= avoid["count"]
    assert math.isfinite(avoid["q_flown"]) and math.isfinite(avoid["q_best_safe"])


def test_bad_arguments_are_one_line_errors(tmp_path):
    with pytest.raises(SystemExit, match="--episodes=0 and --lookback=4 must be >= 1"):
        calib.main([str(tmp_path / "x.pt"), "--episodes", "0"])
    with pytest.raises(SystemExit, match="critic_calibration: "):
        calib.main([str(tmp_path / "missing.pt")])
