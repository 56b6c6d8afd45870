"""Crash-safe checkpoints.

A checkpoint is written to a temporary file in the same folder, flushed to disk and
then renamed over the old one (``os.replace`` is atomic on POSIX), so a run killed at
any moment leaves either the previous checkpoint or the new one, never a torn file.
Contents are plain tensors, numbers, strings and dicts, so they load with
``torch.load(..., weights_only=True)``.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Atomically write ``payload`` (tensors, numbers, strings, dicts, lists)."""
    _atomic_write(Path(path), lambda handle: torch.save(payload, handle))


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` (no arbitrary code runs)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # a foreign or damaged file: say so in one line (torch's own message has many)
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        first = first if len(first) <= 120 else first[:117] + "..."
        raise ValueError(f"checkpoint {str(path)!r} cannot be read as a code-torchrl checkpoint ({first})") from None


def save_json(path: str | os.PathLike, data: Any) -> None:
    """Atomically write a JSON summary."""
    save_text(path, json.dumps(data, indent=2, sort_keys=True))


def save_text(path: str | os.PathLike, text: str) -> None:
    """Atomically write a text file (a run's ``config.yaml``)."""
    data = text.encode()
    _atomic_write(Path(path), lambda handle: handle.write(data))
