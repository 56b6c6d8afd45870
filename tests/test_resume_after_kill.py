"""A run killed by SIGKILL at any moment continues with ``train.resume=true``.

Each case runs ``code-train`` in a subprocess that kills itself (``SIGKILL``: no handler, no
``finally``) at one point of its writes: before the first checkpoint, halfway through writing
the config, the first buffer or the first checkpoint (the temporary file holds half the bytes,
as a kill inside ``code_torchrl.checkpoint``'s atomic write leaves it), and after the first
checkpoint. The same command with ``train.resume=true`` must then finish the run, leave no
temporary file, and have continued from the checkpoint where one was written.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from code_torchrl.checkpoint import load_checkpoint
from test_run_folder import TINY, code_train

pytestmark = pytest.mark.slow

# Replaces the atomic write of code_torchrl.checkpoint: at the NTH write of a file whose name
# starts with PREFIX, kill the process at the write's start ("start") or after half its bytes
# reached the temporary file ("half").
DRIVER = textwrap.dedent("""
    import io, os, signal, sys, tempfile
    import code_torchrl.checkpoint as checkpoint

    prefix, nth, how = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    real, seen = checkpoint._atomic_write, [0]

    def killing_write(path, write):
        if path.name.startswith(prefix):
            seen[0] += 1
            if seen[0] == nth:
                if how == "half":
                    data = io.BytesIO()
                    write(data)
                    fd, _ = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
                    os.write(fd, data.getvalue()[: len(data.getvalue()) // 2])
                    os.fsync(fd)
                os.kill(os.getpid(), signal.SIGKILL)
        real(path, write)

    checkpoint._atomic_write = killing_write
    sys.argv = ["code-train", *sys.argv[4:]]
    from code_torchrl.train import main
    main()
""")

# TINY saves at episodes 8 and 16: buffer-000000008.pt, then checkpoint.pt, then at 16 the same
KILL_POINTS = {
    "before the first checkpoint": ("buffer-", 1, "start"),
    "during the config write": ("config.yaml", 1, "half"),
    "during the first buffer write": ("buffer-", 1, "half"),
    "during the first checkpoint write": ("checkpoint.pt", 1, "half"),
    "after the first checkpoint": ("buffer-", 2, "start"),
    "during a later buffer write": ("buffer-", 2, "half"),
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_a_run_killed_at_any_point_resumes(tmp_path, point):
    prefix, nth, how = KILL_POINTS[point]
    run = tmp_path / "run"
    args = [*TINY, f"hydra.run.dir={run}"]
    killed = subprocess.run([sys.executable, "-c", DRIVER, prefix, str(nth), how, *args],
                            capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert not (run / "summary.json").exists()
    had_checkpoint = (run / "checkpoint.pt").is_file()
    assert had_checkpoint == (nth == 2)

    resumed = code_train(tmp_path, *args, "train.resume=true")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert json.loads((run / "summary.json").read_text())["episodes"] == 16
    assert not list(run.glob(".*.tmp")) and not list(run.glob("previous-*"))
    assert sorted(p.name for p in run.glob("buffer*.pt")) == ["buffer-000000016.pt"]
    log = (run / "train.log").read_text() if (run / "train.log").is_file() else ""
    assert ("resumed from" in log and "at episode 8" in log) == had_checkpoint, log[-2000:]
    assert load_checkpoint(run / "checkpoint.pt")["counters"]["episodes"] == 16


def test_an_unresolved_config_of_an_earlier_version_is_compared_resolved(tmp_path):
    """Earlier versions wrote config.yaml with interpolations (``${.features}``): a run killed
    before its first checkpoint is still continued, not refused as another config."""
    run = tmp_path / "run"
    args = [*TINY, f"hydra.run.dir={run}"]
    killed = subprocess.run([sys.executable, "-c", DRIVER, "buffer-", "1", "start", *args],
                            capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    config = (run / "config.yaml").read_text()
    assert "actor_features: ego" in config  # written resolved
    (run / "config.yaml").write_text(config.replace("actor_features: ego", "actor_features: ${.features}"))
    resumed = code_train(tmp_path, *args, "train.resume=true")
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert json.loads((run / "summary.json").read_text())["episodes"] == 16


def test_the_saved_config_names_the_run_folder(tmp_path):
    run = tmp_path / "run"
    proc = code_train(tmp_path, *TINY, "train.episodes=8", f"hydra.run.dir={run}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = (run / "config.yaml").read_text()
    assert "${" not in text and f"run_dir: {run}" in text
    assert Path(load_checkpoint(run / "checkpoint.pt")["config"]["run_dir"]) == run
