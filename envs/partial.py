"""Partial resets at the cost of the environments they start, not of the whole batch.

A collector resets a few of the B environments on almost every step. Two things there
used to cost as much as a step of all B:

- the observation after the reset. Only the reset environments' rows of it are used
  (TorchRL keeps every other row from the step before), so :class:`ResetObserver`
  gathers those environments' columns of the workspace into a small workspace and
  observes only them, with the same kernel (every operation of the observation is
  elementwise per environment, so the rows come out exactly as a full observation
  would give them; the one transcendental function, the headings' cosines, is computed
  on the full workspace as before and gathered);
- TorchRL's merge of the reset rows into the running tensordict (``torch.where`` with a
  bool mask over every leaf). :func:`merge_reset_rows` does the same with a copy and an
  ``index_copy`` per leaf.

:func:`put_reset_rows` does that merge from the reset environments' rows alone, for
``SwarmAvoidanceEnv.step_and_maybe_reset`` (the path of ``env.rollout`` with auto-reset).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from .kernel import BatchedKernel
from .rules import TaskRules
from .workspace import Workspace

#: The workspace buffers the observation reads (everything else it computes from them).
_OBSERVED = ("objects", "heading_unit", "step_length", "present", "active", "current_wp", "state")


class ResetObserver:
    """The observation of some of ``ws``'s environments, computed in a workspace sized to them.

    Workspaces of 1, 2, 4, … columns are built on first use (at most log2(B) + 1 of them);
    ``k`` environments are observed in the one of ``k`` columns rounded up to a power of
    two, the spare columns repeating the last environment.
    """

    def __init__(self, rules: TaskRules, ws: Workspace, device: torch.device) -> None:
        self.rules, self.ws, self.device = rules, ws, device
        self.n, self.m = ws.uav_xy.shape[0], ws.obstacle_xy.shape[0]
        self._small: dict[int, tuple[Workspace, BatchedKernel]] = {}

    def worthwhile(self, k: int) -> bool:
        """Whether observing ``k`` environments apart is cheaper than observing all B: the gathers and
        the fixed cost of some thirty operations pay off from about an eighth of the batch down
        (measured on the CPU; at small B the operations' fixed cost dominates either way)."""
        return k > 0 and 8 * (1 << (k - 1).bit_length()) <= self.ws.batch

    def _workspace(self, k: int) -> tuple[Workspace, BatchedKernel]:
        size = 1 << (k - 1).bit_length()
        if size not in self._small:
            small = Workspace(self.rules, self.n, self.m, self.ws.n_waypoints, size, self.device)
            self._small[size] = (small, BatchedKernel(self.rules, small, self.device))
        return self._small[size]

    def observe(self, idx: torch.Tensor, steps: torch.Tensor, compact: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Observation [B, n, V, 4, 2], visibility [B, n, V] and state [B, S] of the environments ``idx``
        (a non-empty index tensor; the rows of the others are zero; with ``compact``, only their k rows).

        Needs ``heading_unit`` and the UAVs' displacements of the current state in ``ws``
        (``BatchedKernel.prepare_headings``); ``steps`` [B] are the running step counts.
        """
        ws, k = self.ws, idx.numel()
        small, kernel = self._workspace(k)
        cols = idx if small.batch == k else torch.cat([idx, idx[-1:].expand(small.batch - k)])
        for name in _OBSERVED:
            src = getattr(ws, name)
            torch.index_select(src, src.dim() - 1, cols, out=getattr(small, name))
        kernel.prepare_pairs()
        obs, visible, state = kernel.observe(steps.index_select(0, cols))
        if small.batch != k:
            obs, visible, state = obs[:k], visible[:k], state[:k]
        if compact:
            return obs, visible, state
        B = ws.batch
        full = (torch.zeros(B, *obs.shape[1:], dtype=obs.dtype, device=self.device),
                torch.zeros(B, *visible.shape[1:], dtype=visible.dtype, device=self.device),
                torch.zeros(B, *state.shape[1:], dtype=state.dtype, device=self.device))
        for out, rows in zip(full, (obs, visible, state)):
            out.index_copy_(0, idx, rows)
        return full


def _mergeable(node: TensorDictBase, reset: TensorDictBase, skip: str | None = None, rows: bool = False) -> bool:
    """Whether :func:`merge_reset_rows` gives exactly what TorchRL's ``where`` merge gives: plain
    tensordicts and tensors, every key of ``reset`` also in ``node`` with the same dtype, shape and
    device (``skip``: a key of ``node`` left out; ``rows``: ``reset`` holds only the reset rows, so
    only the shapes after the first dimension must agree)."""
    if type(node) is not TensorDict or type(reset) is not TensorDict or node.is_locked:
        return False
    keys = set(node.keys())
    if any(key not in keys for key in reset.keys()):
        return False
    for key, val in node.items():
        if key == skip:
            continue
        other = reset._get_str(key, None)
        if type(val) is TensorDict:
            if other is None:
                other = val.empty()
            if not _mergeable(val, other, rows=rows):
                return False
        elif type(val) is not torch.Tensor:
            return False
        elif other is not None and (type(other) is not torch.Tensor or other.dtype != val.dtype
                                    or _shape_differs(other, val, rows) or other.device != val.device):
            return False
    return True


def _shape_differs(reset_leaf: torch.Tensor, leaf: torch.Tensor, rows: bool) -> bool:
    return reset_leaf.shape[1:] != leaf.shape[1:] if rows else reset_leaf.shape != leaf.shape


def _merge(node: TensorDict, reset: TensorDict, idx: torch.Tensor, rows: bool = False) -> None:
    for key, val in list(node.items()):
        other = reset._get_str(key, None)
        if type(val) is TensorDict:
            _merge(val, other if other is not None else val.empty(), idx, rows)
            continue
        new = val.clone(memory_format=torch.contiguous_format)
        if other is None:
            new.index_fill_(0, idx, 0)  # TorchRL pads the keys the reset does not return with 0
        else:
            new.index_copy_(0, idx, other if rows else other.index_select(0, idx))
        node._set_str(key, new, inplace=False, validated=True)


def merge_reset_rows(tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> bool:
    """Pop the partial ``"_reset"`` mask [B, 1] of ``tensordict`` and put the reset rows of
    ``tensordict_reset`` into it as new tensors (the other rows keep their values; keys the reset
    does not return get 0 in the reset rows), as TorchRL's partial-reset merge does.

    Returns False, changing nothing, where the structures are not the plain ones this handles
    (the caller then uses TorchRL's merge).
    """
    if not _mergeable(tensordict, tensordict_reset, skip="_reset"):
        return False
    reset = tensordict.pop("_reset")
    _merge(tensordict, tensordict_reset, reset.reshape(tensordict.batch_size[0], -1).any(-1).nonzero().squeeze(-1))
    return True


def rows_mergeable(tensordict: TensorDictBase, rows: TensorDict) -> bool:
    """Whether :func:`put_reset_rows` can put a reset's rows shaped like ``rows`` into ``tensordict``
    with the same result as TorchRL's merge (the structures :func:`merge_reset_rows` handles)."""
    return _mergeable(tensordict, rows, rows=True)


def put_reset_rows(tensordict: TensorDict, rows: TensorDict, idx: torch.Tensor) -> None:
    """Put ``rows`` (a reset's outputs for the environments ``idx`` only, batch ``[k]``) into
    ``tensordict`` as new tensors, as :func:`merge_reset_rows` does with a full reset's outputs
    (check the structures with :func:`rows_mergeable` first)."""
    _merge(tensordict, rows, idx, rows=True)
