"""bench/time_to_success.py: the wall time to a success level per (num_envs, updates per episode) cell."""
from __future__ import annotations

import json

import pytest
import yaml

from _bench import load_bench

bench = load_bench("time_to_success")


def fake_run(root, envs, upe, seed, time_s=None, episodes=1000):
    """A finished run folder as code-train leaves it (config, summary, an empty log folder)."""
    run = root / f"envs{envs}-upe{upe}" / f"seed{seed}"
    (run / "tensorboard").mkdir(parents=True)
    cfg = {"env": {"name": "3u2o"}, "reward": "ave", "seed": seed, "algo": {"name": "code", "actor_update": "dpg",
           "updates_per_episode": upe}, "train": {"num_envs": envs}}
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    summary = {"episodes": episodes, "wall_time_s": time_s or 500.0,
               "time_s": {"collection_s": 0.1 * (time_s or 500.0), "update_s": 0.8 * (time_s or 500.0)},
               "gradient_steps": {"critic": 2 * episodes},
               "time_to_success_s": {} if time_s is None else {"0.90": time_s},
               "eval": {"success_rate": 0.9}, "eval_last": {"success_rate": 0.8}}
    if time_s is not None:
        summary["stopped_at_success"] = 0.9
    (run / "summary.json").write_text(json.dumps(summary))


def test_cells_count_the_seeds_that_reached_the_level(tmp_path, capsys):
    fake_run(tmp_path, 4, 1.0, 0, time_s=100.0, episodes=800)
    fake_run(tmp_path, 4, 1.0, 1, time_s=140.0, episodes=1200)
    fake_run(tmp_path, 16, 1.0, 0, time_s=None, episodes=6000)  # never reached it: full budget
    bench.main([str(tmp_path), "--json", str(tmp_path / "out.json"), "--figure", str(tmp_path / "fig.png")])
    lines = capsys.readouterr().out.splitlines()
    assert lines[2].startswith("| 1 | 4 | 2/2 | 120 ± 28 | 120 [100, 140] | 1,000 ± 283 | 2,000 ± 566 | "
                               "10% / 80% | 0.90 / 0.80 |")
    assert lines[3] == "| 1 | 16 | 0/1 | — | — | — | — | 10% / 80% | 0.90 / 0.80 |"
    saved = json.loads((tmp_path / "out.json").read_text())
    assert (sorted(r["time_s"] or 0 for r in saved["runs"]) == [0, 100.0, 140.0]
            and (tmp_path / "fig.png").stat().st_size > 0)


def test_a_folder_without_finished_runs_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        bench.main([str(tmp_path)])
    assert err.value.code == 2
    assert "holds no finished run" in capsys.readouterr().err.splitlines()[-1]
