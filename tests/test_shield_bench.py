"""bench/shield.py: chosen and last actors with and without the shield, on the run's test episodes."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _checkpoints import write_untrained_checkpoint  # noqa: E402

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "shield.py"
spec = importlib.util.spec_from_file_location("shield_bench", SCRIPT)
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_every_actor_and_setting_is_a_row(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "checkpoint.pt", env="2u1o")
    results = bench.measure([str(ckpt)], [1.0], straight=True)
    assert set(results) == {(w, s) for w in ("best", "last", "straight path") for s in ("none", "shield 1 m")}
    straight, shielded = results[("straight path", "none")][0], results[("straight path", "shield 1 m")][0]
    assert shielded["collision_rate"] < straight["collision_rate"]  # the path follower alone flies into the obstacle
    text = bench.table(results)
    assert text.count("\n") == 2 + len(results) - 1 and "| straight path | shield 1 m | 1 |" in text


def test_bad_arguments_are_one_line_errors(tmp_path):
    with pytest.raises(SystemExit, match="--buffers \\[-1.0\\] is invalid"):
        bench.main([str(tmp_path / "x.pt"), "--buffers", "-1"])
    with pytest.raises(SystemExit, match="is not a file"):
        bench.main([str(tmp_path / "x.pt")])


def test_other_episodes_and_the_shields_share(tmp_path):
    ckpt = write_untrained_checkpoint(tmp_path / "checkpoint.pt", env="2u1o")
    results = bench.measure([str(ckpt)], [1.0], straight=False, seed=30000000, episodes=7)
    shielded, alone = results[("best", "shield 1 m")][0], results[("best", "none")][0]
    assert "shield_share" in shielded and "shield_share" not in alone
    assert "| best | none | 1 |" in bench.table(results) and " – |" in bench.table(results)
    with pytest.raises(SystemExit, match="--episodes 0 is invalid"):
        bench.main([str(ckpt), "--seed", "1", "--episodes", "0"])
