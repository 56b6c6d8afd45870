"""Episodic replay: whole episodes as rows of a TorchRL replay buffer.

The collector (``trajs_per_batch``) plays the role of the paper's temporary buffer: it
yields only complete episodes, padded in time with ``("collector", "mask")``. Here each
episode is padded to the environment's horizon and stored as one row of a
``LazyTensorStorage``, so a sample is a ``[E, T]`` batch of episodes for the GRU, and a
batched environment can never interleave two trajectories (the ``SliceSampler`` trap
described in the notes).
"""
from __future__ import annotations

from typing import Iterable

import torch
from tensordict import TensorDict, TensorDictBase, pad
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer

MASK_KEY = ("collector", "mask")


class EpisodeReplayBuffer:
    """A replay buffer of padded episodes ``[capacity, horizon]`` holding ``keys`` only.

    ``keys`` are what the loss reads (``loss.in_keys``): sensors, metrics and ids stay out.
    """

    def __init__(
        self,
        capacity: int,
        horizon: int,
        batch_episodes: int,
        keys: Iterable[NestedKey],
        device: torch.device | str = "cpu",
    ) -> None:
        self.horizon = horizon
        self.keys = list(keys)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(capacity, device=device, ndim=1),
            sampler=RandomSampler(),
            batch_size=batch_episodes,
        )

    def __len__(self) -> int:
        return len(self.buffer)

    def extend(self, episodes: TensorDictBase) -> None:
        """Add ``[k, t]`` padded episodes (``t <= horizon``) from the collector."""
        episodes = episodes.select(*self.keys, strict=False)
        length = episodes.shape[1]
        if length > self.horizon:
            raise ValueError(f"episode length {length} exceeds the buffer horizon {self.horizon}")
        if length < self.horizon:
            episodes = pad(episodes, [0, 0, 0, self.horizon - length])
        self.buffer.extend(episodes)

    def sample(self) -> TensorDictBase:
        return self.buffer.sample()

    def state_dict(self) -> dict:
        """The filled rows only (not the whole preallocated storage) and the write cursor.

        Plain nested dicts of tensors, so the file loads with ``weights_only=True``.
        """
        filled = len(self.buffer)
        rows = self.buffer.storage[:filled].clone().to_dict() if filled else {}  # clone: a view would save the whole storage
        return {"format": 2, "rows": rows, "filled": filled, "writer": self.buffer._writer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s rows at the same positions, so sampling continues as it would have."""
        if state.get("format") != 2:  # earlier versions saved the ReplayBuffer's own state (whole storage)
            self.buffer.load_state_dict(state)
            return
        if state["filled"]:
            rows = TensorDict(state["rows"], batch_size=[state["filled"], self.horizon])
            self.buffer.extend(rows.select(*self.keys, strict=False))  # earlier buffers kept keys no loss reads
        self.buffer._writer.load_state_dict(state["writer"])
