"""``env.rollout`` with auto-reset, each step written straight into the rollout's ``[B, T]`` buffers.

TorchRL's generic rollout (``EnvBase.rollout`` → ``_rollout_nonstop``) keeps every step's
tensordict (fresh output tensors, plus the copies its partial-reset merge makes) and stacks
them into ``[B, T]`` at the end: every output is written twice, into memory that is fresh
each time, and the stacking alone cost as much as the compiled step (``docs/performance.md``).
Here the buffers of the result are allocated once, up front, and each step writes into its
time slice: the step's outputs into ``("next", ...)[:, t]`` and, as the next step's root
(what ``step_mdp`` would carry over), into ``[:, t + 1]``; the new episodes of finished
environments overwrite their rows there. Only the keys the policy writes (the action, any of
its own) are kept per step and stacked at the end, as TorchRL does.

The result is TorchRL's, tensor for tensor (``tests/test_env_rollout.py`` runs both side by
side); the per-step bookkeeping it reproduces is TorchRL's ``_rollout_nonstop``,
``step_mdp`` (the root keeps every key but the rewards) and the partial-reset merge
(the policy's keys are zero in the reset rows).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

Key = tuple[str, ...]


def leaves(td: TensorDictBase) -> dict[Key, torch.Tensor]:
    """The leaves of ``td`` by their full key, always a tuple (``"state"`` is ``("state",)``)."""
    return {key if isinstance(key, tuple) else (key,): val for key, val in td.items(True, True)}


def build(template: TensorDictBase, leaves: dict[Key, torch.Tensor], batch: tuple[int, ...] = (),
          prefix: Key = ()) -> TensorDict:
    """A tensordict shaped like ``template`` (its keys in its order, nested tensordicts with their batch
    dimensions after the first), holding ``leaves``; ``batch`` replaces the first batch dimension (``[B, T]``
    for the stacked result). Built without per-leaf validation: the shapes are right by construction."""
    dims = tuple(batch) + tuple(template.batch_size[1:]) if batch else template.batch_size
    out = {}
    for key, val in template.items():
        path = prefix + (key,)
        out[key] = build(val, leaves, batch, path) if isinstance(val, TensorDictBase) else leaves[path]
    return TensorDict._new_unsafe(out, batch_size=torch.Size(dims), device=template.device)


class RolloutBuffers:
    """The ``[B, T, ...]`` tensors of a rollout's result for the environment's own keys: the root ones
    (those a reset returns) and the step's outputs under ``"next"``; ``root_views(t)`` / ``next_views(t)``
    are their time slices ``[:, t]`` (views: writing them writes the result).

    Written in place, slice by slice, they are the result itself: the memory is written once. (Staging
    time-major and transposing at the end makes each step's writes contiguous and the kernel twice as
    fast, but the transposing copy into fresh memory costs as much again: measured no faster.)
    """

    def __init__(self, first: TensorDictBase, next_layout: dict[Key, tuple[torch.Size, torch.dtype]], T: int) -> None:
        B, have = first.batch_size[0], leaves(first)
        self.root = {key: torch.empty((B, T, *have[key].shape[1:]), dtype=have[key].dtype, device=first.device)
                     for key in next_layout if key in have}
        self.next = {key: torch.empty((B, T, *shape), dtype=dtype, device=first.device)
                     for key, (shape, dtype) in next_layout.items()}

    def root_views(self, t: int) -> dict[Key, torch.Tensor]:
        return {key: buf[:, t] for key, buf in self.root.items()}

    def next_views(self, t: int) -> dict[Key, torch.Tensor]:
        return {key: buf[:, t] for key, buf in self.next.items()}


class PolicyKeys:
    """The keys of the root tensordict that are not the environment's (the action, the policy's own keys,
    keys of a tensordict passed in): carried from step to step as ``step_mdp`` carries them, zero in the
    rows of a partial reset as TorchRL's merge pads them, and kept per step for stacking."""

    def __init__(self) -> None:
        self.carried: dict[Key, torch.Tensor] = {}
        self.steps: list[dict[Key, torch.Tensor]] = []

    def record(self, leaves: dict[Key, torch.Tensor]) -> None:
        self.carried = leaves
        self.steps.append(leaves)

    def zero_rows(self, idx: torch.Tensor) -> None:
        """The reset rows ``idx`` of the carried keys set to zero, in new tensors (the stored steps keep theirs)."""
        self.carried = {key: val.clone(memory_format=torch.contiguous_format).index_fill_(0, idx, 0)
                        for key, val in self.carried.items()}

    def stacked(self) -> dict[Key, torch.Tensor]:
        return {key: torch.stack([step[key] for step in self.steps], 1) for key in self.steps[0]}


def split_root(td: TensorDictBase, views: dict[Key, torch.Tensor], keys: list[Key] | None
               ) -> dict[Key, torch.Tensor] | None:
    """The policy's leaves of the root ``td`` after the policy ran; the environment's leaves that the
    policy replaced are copied into their views (the result holds what the root held, as TorchRL's
    stacking would). ``None`` where the structure is not one the direct rollout handles: other leaf keys
    than ``keys`` (the first step's), leaves that are not plain tensors of batch ``[B]``."""
    B = td.batch_size[0]
    own: dict[Key, torch.Tensor] = {}
    seen = 0
    for key, val in td.items(True, True):
        key = key if isinstance(key, tuple) else (key,)
        view = views.get(key)
        if view is None:
            if type(val) is not torch.Tensor or val.dim() == 0 or val.shape[0] != B or val.device != td.device:
                return None
            own[key] = val
        else:
            seen += 1
            if val is not view:
                if type(val) is not torch.Tensor or val.shape != view.shape or val.dtype != view.dtype:
                    return None
                view.copy_(val)
    if seen != len(views) or (keys is not None and list(own) != keys):
        return None
    return own

