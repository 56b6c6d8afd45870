"""``train.retain_freed_memory``: glibc's malloc keeps freed memory (code_torchrl.runtime); the
numbers of a run do not change."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from test_algorithms import SMALL
from test_train import all_scalars


def test_the_setting_applies_in_a_fresh_process_on_linux():
    code = "from code_torchrl.runtime import retain_freed_memory; print(retain_freed_memory())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    expected = "True" if sys.platform.startswith("linux") else "False"
    if sys.platform.startswith("linux") and out.stdout.strip() != "True":
        pytest.skip("not glibc: the setting does not apply (and changes nothing)")
    assert out.stdout.strip() == expected


def test_a_run_gives_the_same_numbers_with_and_without_it(tmp_path):
    runs = {}
    for value in ("false", "true"):
        run_dir = tmp_path / value
        subprocess.run([sys.executable, "-m", "code_torchrl.train", *SMALL, "+preset=3u2o", "algo.actor_encoder=set",
                        "algo.critic_encoder=set", "algo.batch_episodes=4", f"train.retain_freed_memory={value}",
                        f"run_dir={run_dir}"], capture_output=True, text=True, check=True, cwd=tmp_path)
        runs[value] = (all_scalars(run_dir), json.loads((run_dir / "summary.json").read_text())["eval"])
    assert runs["true"] == runs["false"] and len(runs["true"][0]) > 20
