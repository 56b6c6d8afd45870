"""bench/update_profile.py splits a code-train update's CPU time into its phases and the loss's parts."""
from __future__ import annotations

import json

import pytest

from _bench import load_bench

bench = load_bench("update_profile")


@pytest.mark.slow
def test_the_phases_of_an_update_add_up_to_its_time():
    row = bench.measure("set", 32, 2, 3, ["train.num_envs=16", "env=2u1o"])
    phases = sum(row[key] for key in ("sample", "forward", "backward", "optimiser"))
    assert row["cpu_ms"] > 0 and abs(phases - row["cpu_ms"]) < 0.05 * row["cpu_ms"] + 1.0
    parts = {key: value for key, value in row.items() if key.startswith("part")}
    assert set(parts) == {"partactor_rollout", "part_value_loss", "partq_with_own_actions", "partupdate_baseline"}
    assert 0 < sum(parts.values()) <= row["forward"] + 1.0  # the parts are inside the forward pass
    assert "aten::" in row["table"] and json.dumps(row)


def test_bad_arguments_are_one_line(capsys, monkeypatch):
    monkeypatch.setattr("sys.argv", ["update_profile.py", "--episodes", "8"])
    with pytest.raises(SystemExit, match="--episodes 8 .* are invalid; allowed: --episodes >= 32"):
        bench.main()
