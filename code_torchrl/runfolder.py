"""What a ``code-train`` run folder holds, and the decisions made from it before any write.

A run folder holds ``config.yaml``, ``checkpoint.pt``, the replay buffer the checkpoint
names (``buffer-<episodes>.pt``), ``summary.json`` once finished, ``tensorboard/`` and
maybe ``train.log`` and ``previous-*/`` (runs moved aside by ``train.overwrite=true``).

:meth:`RunFolder.check` only reads: it decides whether a command starts a new run,
continues one, skips a finished one or is rejected (another config in the folder, an
existing checkpoint without ``train.resume``), so a rejected command writes nothing.
:meth:`RunFolder.commit` is the first write, made once everything else was validated.
"""
from __future__ import annotations

import json
import logging
import re
import time
from pathlib import Path
from typing import Any

import yaml
from omegaconf import DictConfig, OmegaConf

from code_torchrl.checkpoint import load_checkpoint, save_text
from code_torchrl.config import ConfigError, config_diff, describe_removed, removed_options_used

CHECKPOINT = "checkpoint.pt"
SUMMARY = "summary.json"
CONFIG = "config.yaml"
LEGACY_BUFFER = "buffer.pt"  # earlier versions: one buffer file, written before the checkpoint
_BUFFER = re.compile(r"buffer-\d+\.pt")
# the temporary files of code_torchrl.checkpoint's atomic writes: .<name>.<random>.tmp
_PARTIAL = re.compile(r"\.(checkpoint\.pt|buffer(-\d+)?\.pt|summary\.json|config\.yaml)\..+\.tmp")

log = logging.getLogger(__name__)


def buffer_name(episodes: int) -> str:
    """The replay buffer saved with the checkpoint at ``episodes``: the name ties the pair."""
    return f"buffer-{episodes:09d}.pt"


class RunFolder:
    """One run folder, read once (``checkpoint.pt`` is loaded at most once).

    ``overwrite=True`` reads nothing: the folder's content is moved aside unread, so even a
    damaged run can be set aside by ``train.overwrite=true``.
    """

    def __init__(self, path: str | Path, overwrite: bool = False) -> None:
        self.path = Path(path)
        self.checkpoint_path = self.path / CHECKPOINT
        if self.path.exists() and not self.path.is_dir():
            raise ConfigError(f"run_dir={str(self.path)!r} is invalid: it is a file; "
                              "allowed: a folder (new or a code-train run's)")
        self.checkpoint: dict[str, Any] | None = None
        self.saved_config: dict[str, Any] | None = None
        self.summary: dict[str, Any] | None = None
        if overwrite:
            return
        self.checkpoint = load_checkpoint(self.checkpoint_path) if self.checkpoint_path.is_file() else None
        self.saved_config = self._saved_config()
        summary_path = self.path / SUMMARY
        if summary_path.is_file():
            try:
                self.summary = json.loads(summary_path.read_text())
            except ValueError as err:
                raise ConfigError(f"{summary_path} cannot be read as JSON ({err}); "
                                  "move it aside or pass train.overwrite=true") from None

    def _saved_config(self) -> dict[str, Any] | None:
        """The config the folder's run trained with: the checkpoint's, else ``config.yaml``'s."""
        if self.checkpoint is not None:
            config = self.checkpoint.get("config")
            if not isinstance(config, dict):
                raise ConfigError(f"{self.checkpoint_path} has no run config; is it a code-train checkpoint?")
            return config
        path = self.path / CONFIG
        if not path.is_file():
            return None
        try:
            config = yaml.safe_load(path.read_text())
        except yaml.YAMLError as err:
            first = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise ConfigError(f"{path} is not valid YAML ({first}); "
                              "move it aside or pass train.overwrite=true") from None
        if not isinstance(config, dict):
            return None
        try:  # earlier versions saved the config unresolved (e.g. algo.actor_features: ${.features})
            return resolved(config, config.get("run_dir"))
        except Exception as err:  # noqa: BLE001 (any OmegaConf resolution error: one line)
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise ConfigError(f"{path} cannot be resolved ({first}); "
                              "move it aside or pass train.overwrite=true") from None

    # ------------------------------------------------------------------ decisions (read only)
    def check(self, cfg: DictConfig, allow_finished: bool = True) -> dict[str, Any] | None:
        """Reject what would mix or lose runs; return the summary of a finished run to skip.

        ``None`` means: train (a new run, or the checkpoint's continued with ``train.resume``).
        """
        if cfg.train.overwrite:
            return None  # the folder's content is moved aside by commit()
        done = self.finished(cfg)
        if allow_finished and done is not None:
            return done
        if self.checkpoint is not None and not cfg.train.resume:
            raise ConfigError(
                f"run folder {str(self.path)!r} already holds a checkpoint; pass train.resume=true to continue it "
                "or train.overwrite=true to start again (the earlier run is moved to a previous-* subfolder)"
            )
        return None

    def finished(self, cfg: DictConfig) -> dict[str, Any] | None:
        """The summary if the folder's run finished at least ``train.episodes`` with this config, or
        stopped at a success rate at least ``train.stop_at_success``.

        Raises :class:`ConfigError` naming the keys that differ when the folder holds another config,
        or the removed options (``config.REMOVED_OPTIONS``) its run used.
        """
        if cfg.train.overwrite:
            return None
        if self.saved_config is not None:
            removed = removed_options_used(self.saved_config)
            if removed:
                raise ConfigError(
                    f"run folder {str(self.path)!r} holds a run trained with {describe_removed(removed)}: today's "
                    "code cannot continue it (its actor still evaluates: code-eval, load_actor); pick another "
                    "run_dir / hydra.run.dir, or pass train.overwrite=true to move that run aside"
                )
            diff = config_diff(self.saved_config, cfg)
            if diff:
                raise ConfigError(
                    f"run folder {str(self.path)!r} holds a run with another config ({'; '.join(diff)}); "
                    "pick another run_dir / hydra.run.dir, or pass train.overwrite=true to move that run aside"
                )
        if self.summary is not None:
            stopped = self.summary.get("stopped_at_success")  # the run ended at train.stop_at_success
            if int(self.summary.get("episodes", 0)) >= cfg.train.episodes or (
                    stopped is not None and 0 < cfg.train.stop_at_success <= stopped):
                return self.summary
        return None

    # ------------------------------------------------------------------ writes
    def commit(self, cfg: DictConfig) -> None:
        """The first write of a validated command: move an old run aside or clean up, then save the config."""
        if self.path.is_dir():
            # under overwrite the checkpoint was not read: only torn temporary files go, the rest moves aside
            removed = self.remove_stale(keep=self.buffer_file(), buffers=not cfg.train.overwrite)
            if removed:
                log.info("%s: removed %s (left by an interrupted run)", self.path, ", ".join(sorted(removed)))
        if cfg.train.overwrite and self.path.is_dir() and any(self.path.iterdir()):
            # keep the earlier run, out of the way of the new one's logs and report
            stamp = time.strftime('%Y%m%d-%H%M%S')
            previous = self.path / f"previous-{stamp}"
            k = 2
            while previous.exists():  # two overwrites within one second
                previous, k = self.path / f"previous-{stamp}-{k}", k + 1
            previous.mkdir()
            for item in list(self.path.iterdir()):
                if not item.name.startswith("previous-") and item.name != "train.log":
                    item.rename(previous / item.name)
            self.checkpoint = None
        if cfg.train.resume and self.checkpoint is None:
            log.info("train.resume=true but no checkpoint in %s: starting a new run", self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        # resolved, as the checkpoint stores it: a run killed before its first checkpoint is compared
        # by this file alone, value for value
        save_text(self.path / CONFIG, OmegaConf.to_yaml(OmegaConf.create(resolved(cfg, str(self.path)))))

    def buffer_file(self) -> str | None:
        """The buffer file the checkpoint was saved with (``buffer.pt`` for earlier versions)."""
        if self.checkpoint is None:
            return None
        return self.checkpoint.get("buffer_file", LEGACY_BUFFER)

    def remove_stale(self, keep: str | None, buffers: bool = True) -> list[str]:
        """Delete temporary files of killed atomic writes and buffers no checkpoint names.

        A kill between the buffer's and the checkpoint's write leaves a buffer newer than
        the learner; it is never loaded, and removed here.
        """
        removed = []
        for item in self.path.iterdir():
            stale_buffer = buffers and _BUFFER.fullmatch(item.name) and item.name != keep
            if item.is_file() and (stale_buffer or _PARTIAL.fullmatch(item.name)):
                item.unlink()
                removed.append(item.name)
        return removed


def resolved(cfg: DictConfig | dict[str, Any], run_dir: Any) -> dict[str, Any]:
    """``cfg`` as plain values with every interpolation resolved, Hydra's node left out and
    ``run_dir`` (``${hydra:runtime.output_dir}``, resolvable only inside Hydra's app) set to ``run_dir``."""
    plain = OmegaConf.to_container(cfg, resolve=False) if isinstance(cfg, DictConfig) else dict(cfg)
    plain.pop("hydra", None)
    plain.pop("run_dir", None)
    out = OmegaConf.to_container(OmegaConf.create(plain), resolve=True)
    if run_dir is not None:
        out["run_dir"] = run_dir
    return out


def remove_if_empty(path: str | Path, stop: str | Path) -> None:
    """Remove ``path`` and its parents up to ``stop`` while they are empty (Hydra creates the run
    folder before the command is validated; a rejected command should leave nothing)."""
    path, stop = Path(path).absolute(), Path(stop).absolute()
    if path == stop or not path.is_dir() or any(path.iterdir()):
        return
    path.rmdir()
    path = path.parent
    while path != stop and stop in path.parents and not any(path.iterdir()):
        path.rmdir()
        path = path.parent
