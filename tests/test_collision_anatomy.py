"""bench/collision_anatomy.py: it counts what the environment reports and finds the obstacle in view."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _checkpoints import write_untrained_checkpoint  # noqa: E402

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "collision_anatomy.py"
spec = importlib.util.spec_from_file_location("collision_anatomy", SCRIPT)
anatomy = importlib.util.module_from_spec(spec)
spec.loader.exec_module(anatomy)


def test_an_untrained_swarm_collides_and_every_collision_is_accounted_for(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "checkpoint.pt", env="3u2o")
    out = anatomy.anatomy(str(ckpt), episodes=32, seed=5, lookback=4, which="last")
    assert out["episodes"] == 32 and out["collisions"] > 0
    assert out["success"] + out["collisions"] <= 32
    assert sum(out["collision_steps"].values()) == out["collisions"]
    assert out["with_obstacle"] + out["between_uavs"] >= out["collisions"]  # a collision is one of the two (or both)
    assert 0 <= out["obstacle_in_view"] <= out["collisions"]


def test_bad_arguments_are_one_line_errors(tmp_path):
    with pytest.raises(SystemExit, match="--episodes=0 and --lookback=4 must be >= 1"):
        anatomy.main([str(tmp_path / "x.pt"), "--episodes", "0"])
    with pytest.raises(SystemExit, match="collision_anatomy: "):
        anatomy.main([str(tmp_path / "missing.pt")])
