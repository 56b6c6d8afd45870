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
        """``batch_episodes`` random episodes ``[E, T]``, cut to the longest of them (``T`` <= horizon).

        Rows are stored padded to the horizon, but an update need not pay for the steps after
        the longest sampled episode's end: the recurrent actor is causal and every other part of
        the losses reads valid steps only, so the columns cut are padding in every row.
        """
        batch = self.buffer.sample()
        mask = batch.get(MASK_KEY, None)
        if mask is not None and mask.ndim == 2 and batch.shape[1] > 1:
            longest = int(mask.any(0).nonzero().max()) + 1 if bool(mask.any()) else 1
            if longest < batch.shape[1]:
                batch = batch[:, :longest]
        return batch

    def episodes(self) -> TensorDictBase:
        """Every held episode, ``[len(self), horizon]`` padded rows in storage order."""
        return self.buffer.storage[: len(self.buffer)]

    def state_dict(self) -> dict:
        """The filled rows only (not the whole preallocated storage) and the write cursor.

        Plain nested dicts of tensors, so the file loads with ``weights_only=True``.
        """
        filled = len(self.buffer)
        # clone: a view would save the whole storage
        rows = self.buffer.storage[:filled].clone().to_dict() if filled else {}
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


class StepReplayBuffer:
    """Whole episodes stored step by step, unpadded, in a storage sized in steps.

    Same interface as :class:`EpisodeReplayBuffer` (its length counts episodes), but only an
    episode's valid steps take memory: at 8U4O, where exploratory episodes last 3-5 of the 100
    steps of the horizon, the same memory holds 20-30 times as many episodes. A sample is a
    ``[E, T]`` batch padded to its longest episode (``T`` <= horizon), masked by
    ``("collector", "mask")``, with zeros after each episode's end as the collector pads.

    TorchRL's ``SliceSampler`` samples slices of stored trajectories, not whole episodes
    padded into a batch, and its storage may cut the oldest episode in two when it wraps; so
    the episode table is kept here: each episode occupies one contiguous range, an episode that
    does not fit before the end of the storage starts again at 0, and the episodes it
    overwrites (oldest first) leave the table.
    """

    def __init__(
        self,
        capacity_steps: int,
        horizon: int,
        batch_episodes: int,
        keys: Iterable[NestedKey],
        device: torch.device | str = "cpu",
    ) -> None:
        if capacity_steps < horizon:
            raise ValueError(f"algo.buffer_steps={capacity_steps} is invalid; allowed: 0 (size in episodes) or "
                             f">= the horizon env.max_steps={horizon}, so that any episode fits")
        self.capacity, self.horizon, self.batch_episodes = capacity_steps, horizon, batch_episodes
        self.keys = [key for key in keys if key != MASK_KEY]
        self.storage = LazyTensorStorage(capacity_steps, device=device, ndim=1)
        # the episode table, a ring of (first step, length) in write order; head = the oldest
        self.starts = torch.zeros(capacity_steps, dtype=torch.long)
        self.lengths = torch.zeros(capacity_steps, dtype=torch.long)
        self.head = self.count = self.cursor = 0

    def __len__(self) -> int:
        return self.count

    @property
    def steps(self) -> int:
        """Valid steps held."""
        return int(self.lengths[self._slots()].sum())

    def _slots(self) -> torch.Tensor:
        return (self.head + torch.arange(self.count)) % self.capacity

    def _drop_oldest(self) -> None:
        self.head = (self.head + 1) % self.capacity
        self.count -= 1

    def _add(self, episode: TensorDictBase) -> None:
        length = episode.shape[0]
        if self.cursor + length > self.capacity:
            # start again at 0; what lies beyond the cursor is the previous lap's oldest episodes
            while self.count and int(self.starts[self.head]) >= self.cursor:
                self._drop_oldest()
            self.cursor = 0
        end = self.cursor + length
        while self.count and self.cursor <= int(self.starts[self.head]) < end:
            self._drop_oldest()
        self.storage.set(torch.arange(self.cursor, end), episode)
        slot = (self.head + self.count) % self.capacity
        self.starts[slot], self.lengths[slot] = self.cursor, length
        self.count += 1
        self.cursor = end

    def extend(self, episodes: TensorDictBase) -> None:
        """Add ``[k, t]`` padded episodes from the collector; only their valid steps are stored."""
        if episodes.shape[1] > self.horizon:
            raise ValueError(f"episode length {episodes.shape[1]} exceeds the buffer horizon {self.horizon}")
        lengths = episodes.get(MASK_KEY).sum(1).tolist()
        data = episodes.select(*self.keys, strict=False)
        for row, length in enumerate(lengths):
            self._add(data[row, :length])

    def sample(self) -> TensorDictBase:
        """``batch_episodes`` episodes drawn uniformly, padded to the longest of them."""
        if not self.count:
            raise RuntimeError("StepReplayBuffer.sample: the buffer is empty")
        return self._padded((self.head + torch.randint(0, self.count, (self.batch_episodes,))) % self.capacity)

    def episodes(self) -> TensorDictBase:
        """Every held episode, oldest first, padded to the longest of them."""
        return self._padded(self._slots())

    def _padded(self, pick: torch.Tensor) -> TensorDictBase:
        start, length = self.starts[pick], self.lengths[pick]
        steps = torch.arange(int(length.max()))
        mask = steps < length[:, None]  # [E, T]
        index = start[:, None] + torch.minimum(steps, length[:, None] - 1)
        batch = self.storage.get(index.reshape(-1)).reshape(index.shape)

        def pad_with_zeros(x: torch.Tensor) -> torch.Tensor:
            keep = mask.reshape(*mask.shape, *([1] * (x.ndim - 2)))
            return torch.where(keep, x, torch.zeros((), dtype=x.dtype, device=x.device))

        batch = batch.apply(pad_with_zeros)
        batch.set(MASK_KEY, mask.to(batch.device))
        return batch

    def state_dict(self) -> dict:
        """The held episodes' steps (not the whole storage), the episode table and the cursor."""
        slots = self._slots()
        rows = (self.storage.get(_step_index(self.starts[slots], self.lengths[slots])).clone().to_dict()
                if self.count else {})
        return {"format": "steps-1", "rows": rows, "starts": self.starts[slots].clone(),
                "lengths": self.lengths[slots].clone(), "cursor": self.cursor, "capacity": self.capacity}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s episodes at the same positions, so sampling continues as it would have."""
        if state.get("format") != "steps-1" or state["capacity"] != self.capacity:
            raise ValueError(f"the saved replay buffer (format {state.get('format')!r}, capacity "
                             f"{state.get('capacity')}) is not a step buffer of algo.buffer_steps={self.capacity}")
        starts, lengths = state["starts"], state["lengths"]
        count = starts.numel()
        if count:
            rows = TensorDict(state["rows"], batch_size=[int(lengths.sum())])
            self.storage.set(_step_index(starts, lengths), rows.select(*self.keys, strict=False))
        self.head, self.count, self.cursor = 0, count, state["cursor"]
        self.starts[:count], self.lengths[:count] = starts, lengths


def _step_index(starts: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """The storage positions of the episodes at ``starts`` with ``lengths``, one after the other."""
    return torch.cat([torch.arange(s, s + n) for s, n in zip(starts.tolist(), lengths.tolist())])


ReplayBufferT = EpisodeReplayBuffer | StepReplayBuffer


def make_replay_buffer(capacity_episodes: int, capacity_steps: int, horizon: int, batch_episodes: int,
                       keys: Iterable[NestedKey], device: torch.device | str = "cpu") -> ReplayBufferT:
    """The buffer of ``algo.buffer_steps`` (> 0: :class:`StepReplayBuffer`) or else of ``algo.buffer_episodes``."""
    if capacity_steps:
        return StepReplayBuffer(capacity_steps, horizon, batch_episodes, keys, device)
    return EpisodeReplayBuffer(capacity_episodes, horizon, batch_episodes, keys, device)


def load_replay_buffer(saved: dict, horizon: int, keys: Iterable[NestedKey], capacity_episodes: int) -> ReplayBufferT:
    """A saved buffer (``state_dict``) rebuilt at its own size, for the tools that read what a run replayed;
    ``capacity_episodes`` sizes the oldest episode buffers, which did not save how full they were."""
    if saved.get("format") == "steps-1":
        buffer: ReplayBufferT = StepReplayBuffer(saved["capacity"], horizon, 1, keys)
    else:
        buffer = EpisodeReplayBuffer(max(saved["filled"] if saved.get("format") == 2 else capacity_episodes, 1),
                                     horizon, 1, keys)
    buffer.load_state_dict(saved)
    return buffer
