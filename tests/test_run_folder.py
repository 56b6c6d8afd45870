"""Run folders through the ``code-train`` CLI: sweeps never share or skip a folder by mistake,
rejected commands write nothing, resumes refuse another config, checkpoint and buffer stay a pair."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from code_torchrl.checkpoint import load_checkpoint

TINY = [
    "train.episodes=16", "train.num_envs=8", "train.warmup_episodes=8", "train.eval_every=16",
    "train.eval_episodes=8", "train.checkpoint_every=8", "train.progress=false", "algo.batch_episodes=4",
    "algo.num_samples=2", "env.max_steps=20",
]


def code_train(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    """``code-train ARGS`` as a user runs it (the installed console script when there is one)."""
    script = shutil.which("code-train", path=str(Path(sys.executable).parent))
    cmd = [script] if script else [sys.executable, "-m", "code_torchrl.train"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=300, cwd=cwd)


def snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    """Every file below ``folder`` with its modification time and content."""
    return {str(p.relative_to(folder)): (p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("code-train: error: "), proc.stderr
    return lines[0]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """One finished tiny run in ``<tmp>/run`` (copied by each test that changes it)."""
    root = tmp_path_factory.mktemp("finished")
    proc = code_train(root, *TINY, f"hydra.run.dir={root / 'run'}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    return root / "run"


def copy_of(run: Path, tmp_path: Path) -> Path:
    shutil.copytree(run, tmp_path / "run")
    return tmp_path / "run"


def test_sweep_over_any_key_gives_one_folder_per_config_and_rerun_skips(tmp_path):
    args = ["-m", "algo.actor_lr=1e-3,1e-4", f"hydra.sweep.dir={tmp_path / 'sweep'}", *TINY]
    first = code_train(tmp_path, *args)
    assert first.returncode == 0, first.stderr[-2000:]
    summaries = sorted((tmp_path / "sweep").glob("2u1o-ave/code/seed0-*/summary.json"))
    assert len(summaries) == 2, first.stdout + first.stderr
    lrs = sorted(load_checkpoint(p.parent / "checkpoint.pt")["config"]["algo"]["actor_lr"] for p in summaries)
    assert lrs == [1e-4, 1e-3]
    stamps = [p.stat().st_mtime_ns for p in summaries]
    second = code_train(tmp_path, *args)
    assert second.returncode == 0, second.stderr[-2000:]
    assert second.stdout.count("skipped") == 2
    assert [p.stat().st_mtime_ns for p in summaries] == stamps


def test_longer_budget_finds_the_same_sweep_folder(tmp_path):
    args = ["-m", "seed=0", f"hydra.sweep.dir={tmp_path}", *TINY]
    assert code_train(tmp_path, *args).returncode == 0
    (folder,) = tmp_path.glob("2u1o-ave/code/seed0-*")
    proc = code_train(tmp_path, *args, "train.episodes=24", "train.resume=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert [p.name for p in tmp_path.glob("2u1o-ave/code/seed0-*")] == [folder.name]
    assert json.loads((folder / "summary.json").read_text())["episodes"] == 24


def test_another_config_in_the_folder_is_one_line_naming_the_keys(finished_run, tmp_path):
    before = snapshot(finished_run)
    line = one_error_line(code_train(tmp_path, *TINY, "algo.actor_lr=1e-3", f"hydra.run.dir={finished_run}"))
    assert "another config" in line and "algo.actor_lr: 0.0005 -> 0.001" in line and "train.overwrite=true" in line
    assert snapshot(finished_run) == before


def test_resume_with_another_config_is_refused_before_any_write(finished_run, tmp_path):
    before = snapshot(finished_run)
    line = one_error_line(code_train(tmp_path, *TINY, "train.resume=true", "env.n_obstacles=2", "train.episodes=24",
                                     f"hydra.run.dir={finished_run}"))
    assert "env.n_obstacles: 1 -> 2" in line and "train.episodes" not in line
    assert snapshot(finished_run) == before


def test_rejected_overwrite_moves_nothing(finished_run, tmp_path):
    before = snapshot(finished_run)
    line = one_error_line(code_train(tmp_path, *TINY, "train.overwrite=true", "env.n_uavs=0",
                                     f"hydra.run.dir={finished_run}"))
    assert "n_uavs=0 is invalid" in line
    assert snapshot(finished_run) == before and not list(finished_run.glob("previous-*"))


def test_overwrite_moves_the_old_run_aside(finished_run, tmp_path):
    run = copy_of(finished_run, tmp_path)
    before = snapshot(run)
    proc = code_train(tmp_path, *TINY, "train.overwrite=true", "algo.actor_lr=1e-3", f"hydra.run.dir={run}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    (previous,) = run.glob("previous-*")
    assert {name: data for name, (_, data) in snapshot(previous).items()} == {n: d for n, (_, d) in before.items()}


@pytest.mark.parametrize("bad", ["env.n_uavs=0", "algo.gamma=1.5", "device=cuda:7"])
def test_rejected_command_leaves_no_folder(tmp_path, bad):
    run = tmp_path / "runs" / "new"
    line = one_error_line(code_train(tmp_path, *TINY, bad, f"hydra.run.dir={run}"))
    assert bad.split("=")[0].split(".")[-1] in line
    assert list(tmp_path.iterdir()) == [], [str(p) for p in tmp_path.rglob("*")]


def test_kill_between_buffer_and_checkpoint_never_feeds_the_newer_buffer(tmp_path, monkeypatch):
    """The buffer of episode 16 is written, the kill comes before its checkpoint: the resumed run
    continues from the checkpoint of episode 8 with the buffer of episode 8, and cleans up."""
    import code_torchrl.train as train_mod
    from test_train import make_cfg

    run = tmp_path / "run"
    real_save = train_mod.save_checkpoint

    def killed_at_16(path, payload):
        if Path(path).name == "checkpoint.pt" and payload["counters"]["episodes"] == 16:
            raise KeyboardInterrupt
        real_save(path, payload)

    monkeypatch.setattr(train_mod, "save_checkpoint", killed_at_16)
    cfg = make_cfg(run, *TINY, "train.episodes=24")
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(cfg)
    monkeypatch.undo()
    assert sorted(p.name for p in run.glob("buffer*.pt")) == ["buffer-000000008.pt", "buffer-000000016.pt"]
    (run / ".checkpoint.pt.x1y2.tmp").write_bytes(b"torn")  # what a kill -9 inside an atomic write leaves
    (run / ".buffer-000000016.pt.z3.tmp").write_bytes(b"torn")
    proc = code_train(tmp_path, *TINY, "train.episodes=24", "train.resume=true", f"hydra.run.dir={run}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert sorted(p.name for p in run.iterdir() if p.is_file()) == [
        "buffer-000000024.pt", "checkpoint.pt", "config.yaml", "summary.json", "train.log"]
    buffer = load_checkpoint(run / "buffer-000000024.pt")
    assert buffer["episodes"] == 24 and buffer["buffer"]["filled"] == 24  # 8 + 16 re-collected, none of the killed 8


def test_buffer_file_holds_only_the_filled_rows(finished_run):
    (path,) = finished_run.glob("buffer-*.pt")
    state = torch.load(path, weights_only=True)["buffer"]
    assert state["filled"] == 16
    assert state["rows"]["agents"]["observation"].shape[:2] == (16, 20)
    assert path.stat().st_size < 1_000_000  # the whole 5000-episode storage would be ~50 MB


def test_hydras_own_logging_choices_still_work(tmp_path):
    """The delayed log file is a hydra/job_logging option of its own, so the others still compose."""
    line = one_error_line(code_train(tmp_path, *TINY, "hydra/job_logging=disabled", "env.n_uavs=0",
                                     f"hydra.run.dir={tmp_path / 'run'}"))
    assert "n_uavs=0 is invalid" in line and list(tmp_path.iterdir()) == []


def test_damaged_checkpoint_is_one_line_and_overwrite_sets_it_aside(finished_run, tmp_path):
    run = copy_of(finished_run, tmp_path)
    (run / "checkpoint.pt").write_bytes(b"not a checkpoint")
    before = snapshot(run)
    line = one_error_line(code_train(tmp_path, *TINY, "train.resume=true", "train.episodes=24", f"hydra.run.dir={run}"))
    assert "cannot be read as a code-torchrl checkpoint" in line and snapshot(run) == before
    proc = code_train(tmp_path, *TINY, "train.overwrite=true", f"hydra.run.dir={run}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    (previous,) = run.glob("previous-*")
    assert (previous / "checkpoint.pt").read_bytes() == b"not a checkpoint"
