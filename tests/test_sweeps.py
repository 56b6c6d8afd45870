"""Hydra multiruns through the launchers: one folder per run, reruns skip finished runs."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

TINY = [
    "train.episodes=8", "train.num_envs=4", "train.warmup_episodes=4", "train.eval_every=8",
    "train.eval_episodes=4", "train.checkpoint_every=8", "train.progress=false", "algo.batch_episodes=2",
    "algo.num_samples=2", "env.max_steps=20",
]


def sweep(tmp_path, launcher: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "code_torchrl.train", "-m", "seed=0,1", f"hydra/launcher={launcher}",
           f"hydra.sweep.dir={tmp_path}", *TINY]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["local_parallel", "submitit_local"])
def test_multirun_writes_one_folder_per_run_and_rerun_skips(tmp_path, launcher):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher" if launcher == "local_parallel"
                        else "hydra_plugins.hydra_submitit_launcher")
    first = sweep(tmp_path, launcher)
    assert first.returncode == 0, first.stderr[-2000:]
    summaries = sorted(tmp_path.glob("2u1o-ave/code/seed*-*/summary.json"))
    assert [p.parent.name.split("-")[0] for p in summaries] == ["seed0", "seed1"]
    stamps = [p.stat().st_mtime_ns for p in summaries]
    assert all(json.loads(p.read_text())["episodes"] >= 8 for p in summaries)
    second = sweep(tmp_path, launcher)
    assert second.returncode == 0, second.stderr[-2000:]
    assert [p.stat().st_mtime_ns for p in summaries] == stamps  # finished runs were not redone
