"""The README says where runs go, how to get the checkpoints its commands use, and what they cost."""
from __future__ import annotations

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()


def test_readme_names_the_multirun_folders_and_their_hash():
    assert "runs/multirun/<env>-<reward>/<algo>/seed<seed>-<hash>/" in README
    from code_torchrl.config import BUDGET_KEYS

    assert all(f"`{key}`" in README for key in BUDGET_KEYS)  # the keys the hash leaves out


def test_every_checkpoint_the_readme_evaluates_is_made_by_a_command_before_it():
    lines = README.splitlines()
    for i, line in enumerate(lines):
        if "code-eval policies=[runs/3u2o-ave/code/seed0/checkpoint.pt" in line:
            assert any("code-train env=3u2o" in earlier for earlier in lines[:i]), line
    assert "bench/reaction_time.py" in README and "3U2O one that the Table 2 comparison and `bench/reaction_time.py` use" in README


def test_readme_states_the_disk_cost_of_a_run():
    assert "Disk per run" in README and "KB per episode" in README


def test_the_vmas_example_has_its_own_extra():
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert [dep for dep in extras["vmas"] if dep.startswith("vmas")]
    assert '".[vmas]"' in (REPO / "examples" / "vmas_navigation.py").read_text()
    assert "vmas" in (REPO / "Makefile").read_text().split("EXTRAS  ?=")[1].splitlines()[0]
