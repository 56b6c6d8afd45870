"""``env.rollout`` with auto-reset, each step written straight into the rollout's ``[B, T]`` buffers.

TorchRL's generic rollout (``EnvBase.rollout`` → ``_rollout_nonstop``) keeps every step's
tensordict (fresh output tensors, plus the copies its partial-reset merge makes) and stacks
them into ``[B, T]`` at the end: every output is written twice, into memory that is fresh
each time, and the stacking alone cost as much as the compiled step (``docs/performance.md``).
Here the buffers of the result are allocated once, up front; each step's outputs are written
into a small time-major stage, which also serves as the next step's root (what ``step_mdp``
would carry over, with the new episodes of finished environments in their rows), and every few
steps the stage goes into the result's time slices ``("next", ...)[:, t]`` and ``[:, t + 1]``
(:class:`RolloutBuffers`). Only the keys the policy writes (the action, any of its own) are kept
per step and stacked at the end, as TorchRL does.

The result is TorchRL's, tensor for tensor (``tests/test_env_rollout.py`` runs both side by
side); the per-step bookkeeping it reproduces is TorchRL's ``_rollout_nonstop``,
``step_mdp`` (the root keeps every key but the rewards) and the partial-reset merge
(the policy's keys are zero in the reset rows).
"""
from __future__ import annotations

import math
import mmap
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase

from .native import OUTPUT_KEYS, fill_columns, pack_rows, put_steps, unpack_rows
from .specs import METRIC_KEYS

if TYPE_CHECKING:
    from .native import NativeKernel
    from .swarm import SwarmAvoidanceEnv

Key = tuple[str, ...]
Policy = Callable[[TensorDictBase], TensorDictBase]

#: the keys of a step's outputs in the compiled kernel's order (the outputs, then the new metrics)
STEP_KEYS: tuple[Key, ...] = tuple(
    ("agents", key) if key in ("observation", "visible", "individual_reward", "reward") else (key,)
    for key in OUTPUT_KEYS
) + tuple(("metrics", key) for key in METRIC_KEYS)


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


HUGE_PAGE = 2 << 20
#: buffers from this size on are given huge pages: glibc's largest mmap threshold (64-bit), above which
#: ``malloc`` maps every block afresh and a rollout's result is faulted in 4 KB pages each time; below it,
#: freed results are handed to the next rollout without faults (huge pages measured no faster there)
HUGE_PAGE_MIN_BYTES = 32 << 20
_THP_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")
_huge_pages: bool | None = None


def huge_pages_usable() -> bool:
    """Whether anonymous memory can be advised into transparent huge pages (Linux, THP in madvise or always
    mode; read once)."""
    global _huge_pages
    if _huge_pages is None:
        try:
            mode = _THP_MODE.read_text()
        except OSError:
            mode = ""
        _huge_pages = (hasattr(mmap, "MADV_HUGEPAGE") and hasattr(mmap, "MAP_PRIVATE")
                       and ("[madvise]" in mode or "[always]" in mode))
    return _huge_pages


def empty_huge(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``torch.empty(shape, dtype=dtype, device=device)``, in transparent huge pages where that is possible and
    the tensor large enough to matter (:data:`HUGE_PAGE_MIN_BYTES`).

    A rollout's result is written once into fresh memory (~135 MB at B = 1024, 3U2O, 100 steps): in 4 KB
    pages that is ~24 k page faults per rollout; 2 MB pages cut them 50-fold (there 485 -> 540 k
    env-steps/s). PyTorch's CPU allocator (``malloc``) has no way to ask for them (glibc's only through
    ``GLIBC_TUNABLES`` at process start), hence one private anonymous mapping per tensor, advised
    ``MADV_HUGEPAGE``, its data from a 2 MB boundary on (so up to 2 MB more is mapped), wrapped by
    ``torch.frombuffer``, which keeps the mapping alive as long as a tensor uses its memory: it is unmapped
    when the last one is freed. Otherwise an ordinary CPU tensor (views, copies, ``.to``, pickling,
    ``torch.save``), except that its storage cannot be resized. Anywhere else (another device or OS, THP off,
    the advice refused): ``torch.empty``.
    """
    numel = math.prod(shape)
    nbytes = numel * dtype.itemsize
    if device.type != "cpu" or nbytes < HUGE_PAGE_MIN_BYTES or not huge_pages_usable():
        return torch.empty(shape, dtype=dtype, device=device)
    try:
        region = mmap.mmap(-1, nbytes + HUGE_PAGE, flags=mmap.MAP_PRIVATE)
        region.madvise(mmap.MADV_HUGEPAGE)
    except (OSError, ValueError):
        return torch.empty(shape, dtype=dtype, device=device)
    start = torch.frombuffer(region, dtype=torch.uint8, count=1).data_ptr()
    return torch.frombuffer(region, dtype=dtype, count=numel, offset=-start % HUGE_PAGE).view(shape)


#: the steps a rollout stages time-major before they go to its result: at most this many, in at most
#: :data:`STAGE_BYTES` (see :class:`RolloutBuffers`)
MAX_STAGE_STEPS = 32
STAGE_BYTES = 16 << 20


class RolloutBuffers:
    """The ``[B, T, ...]`` tensors of a rollout's result for the environment's own keys (the root ones, those
    a reset returns, and the step's outputs under ``"next"``), and the stage each step is written into first.

    A step writes every environment's outputs, some sixteen rows each, most of them a few bytes (flags,
    rewards, metrics); in ``[B, T]`` memory those rows lie T rows apart, each in a cache line (and often a
    page) of its own, and written there the compiled step took 2.5x as long as into contiguous ``[B]``
    tensors. So step ``t`` is written into slot ``t % K`` of a time-major stage (contiguous ``[B, ...]``
    rows, :meth:`next_views`), and every K steps :meth:`flush` copies the slots into the result, each
    environment's K rows of a key as one run.

    A slot is also the next step's root (:meth:`root_views`): the root of step ``t + 1`` is the outputs of
    step ``t`` but for the reward and for the rows of the environments that start a new episode there.
    Those rows are overwritten in the slot, after :meth:`keep_rows` has kept the outputs they held; the
    flush writes each slot into both ``("next", ...)[:, t]`` and ``[:, t + 1]``, with the kept rows in
    ``("next", ...)[:, t]`` (half the memory traffic of a second copy of every row, written by the step
    for the root). The compiled flush (:func:`~code_torchrl.envs.native.put_steps`) writes the result's
    long runs with non-temporal stores.

    Measured alternatives, all slower: the whole rollout staged and transposed at the end (the stage as
    large as the result, read back from memory); observations and states (most of the bytes) written
    straight into the result and only the small rows staged; the result in huge pages below
    :data:`HUGE_PAGE_MIN_BYTES` (fresh pages each rollout, where ``malloc`` hands over the last result's,
    already paged in); a stage of fewer than ~20 steps (3U2O, B = 1024).
    """

    def __init__(self, first: TensorDictBase, next_layout: dict[Key, tuple[torch.Size, torch.dtype]], T: int,
                 native: NativeKernel | None = None) -> None:
        B, have, dev = first.batch_size[0], leaves(first), first.device
        self.root_keys = [key for key in next_layout if key in have]
        self.root = {key: empty_huge((B, T, *have[key].shape[1:]), have[key].dtype, dev) for key in self.root_keys}
        self.next = {key: empty_huge((B, T, *shape), dtype, dev) for key, (shape, dtype) in next_layout.items()}
        step_bytes = B * sum(math.prod(shape) * dtype.itemsize for shape, dtype in next_layout.values())
        # two slots at least: a step reads the root in the last one and writes its outputs into the next
        self.K = max(2, min(T, MAX_STAGE_STEPS, STAGE_BYTES // max(step_bytes, 1)))
        self.stage = {key: torch.empty((self.K, B, *shape), dtype=dtype, device=dev)
                      for key, (shape, dtype) in next_layout.items()}
        # each slot's views, made once (a step asks for them three times)
        self.slots = [{key: buf[j] for key, buf in self.stage.items()} for j in range(self.K)]
        self.slot_roots = [{key: slot[key] for key in self.root_keys} for slot in self.slots]
        self.slot_outputs = [list(slot.values()) for slot in self.slots]  # in the layout's (the kernel's) order
        self.slot_metrics = [{key: slot[("metrics", key)] for key in METRIC_KEYS} for slot in self.slots]
        self.first_root = {key: buf[:, 0] for key, buf in self.root.items()}
        self.is_root = [key in self.root for key in self.stage]
        self.T, self.start, self.native = T, 0, native  # start: the first step the stage holds (a multiple of K)
        # per slot, the indices of the environments its step finished (they index the slot's kept rows)
        self.finished = torch.empty((self.K, B), dtype=torch.int64, device=dev)
        # what a slot held before the next root overwrote it, to put back into the outputs: the new
        # episodes' rows, packed (step -> (rows, packed)), and whole leaves ((step, key, values), in the
        # order kept: put back last first)
        self.kept_rows: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self.kept_leaves: list[tuple[int, Key, torch.Tensor]] = []

    def next_views(self, t: int) -> dict[Key, torch.Tensor]:
        """Where the outputs of step ``t`` go: its slot."""
        return self.slots[t % self.K]

    def root_views(self, t: int) -> dict[Key, torch.Tensor]:
        """Where the root of step ``t`` is: the slot of step ``t - 1`` (the first step's in the result)."""
        return self.first_root if t == 0 else self.slot_roots[(t - 1) % self.K]

    def keep_rows(self, t: int, idx: torch.Tensor) -> None:
        """Keep the outputs of step ``t`` in the rows ``idx`` of the root's keys, before the new
        episodes there overwrite them in the slot (which becomes the next root); :meth:`flush` puts them back."""
        self.kept_rows[t] = (idx, pack_rows(self.native, list(self.slot_roots[t % self.K].values()), idx))

    def replace_root(self, t: int, key: Key, value: torch.Tensor) -> None:
        """The root of step ``t`` holds ``value`` at ``key`` (a leaf the policy replaced, a full reset's)."""
        view = self.root_views(t)[key]
        if t > 0:  # the slot holds step t - 1's outputs (flushed only when step t is about to be written)
            held = view.clone()
            if t - 1 in self.kept_rows:  # and the new episodes' rows: what the step returned there is kept
                idx, packed = self.kept_rows[t - 1]
                rows = unpack_rows(packed, list(self.slot_roots[(t - 1) % self.K].values()))
                held.index_copy_(0, idx, rows[self.root_keys.index(key)])
            self.kept_leaves.append((t - 1, key, held))
        view.copy_(value)

    def full(self, t: int) -> bool:
        """Whether the stage holds K steps before step ``t`` (time to :meth:`flush`)."""
        return t - self.start >= self.K

    def flush(self, t: int) -> None:
        """The staged steps before ``t`` into the result: their outputs, the roots that follow them, and what
        was kept put back into the outputs (the kept leaves last kept first: each holds what the slot held
        before it was kept)."""
        n = t - self.start
        if n <= 0:
            return
        kept = [(step, idx, packed) for step, (idx, packed) in self.kept_rows.items()]
        put_steps(self.native, list(self.next.values()), [buf[:n] for buf in self.stage.values()],
                  self.start, [self.root.get(key) for key in self.stage], self.start + 1, kept, self.is_root)
        for step, key, held in reversed(self.kept_leaves):
            self.next[key][:, step].copy_(held)
        self.kept_rows.clear()
        self.kept_leaves.clear()
        self.start = t

    def result_step(self, s: int) -> tuple[dict[Key, torch.Tensor], dict[Key, torch.Tensor]]:
        """The root and the outputs of step ``s`` in the result (a flushed step): views ``[:, s]``."""
        return {key: buf[:, s] for key, buf in self.root.items()}, {key: buf[:, s] for key, buf in self.next.items()}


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


def _plain_leaves(td: TensorDict, prefix: Key, out: dict[Key, torch.Tensor]) -> bool:
    """The leaves of ``td`` into ``out`` by full key, in ``items(True, True)``'s order, where every value is a
    plain tensor or a plain ``TensorDict`` (False at anything else). Reads the tensordict's own dict
    (``_tensordict``): the generic ``items`` walk, run on every step's root, cost ~40 µs per step."""
    for key, val in td._tensordict.items():
        kind = type(val)
        if kind is torch.Tensor:
            out[prefix + (key,)] = val
        elif kind is not TensorDict or not _plain_leaves(val, prefix + (key,), out):
            return False
    return True


def split_root(td: TensorDictBase, views: dict[Key, torch.Tensor], keys: list[Key] | None
               ) -> tuple[dict[Key, torch.Tensor], dict[Key, torch.Tensor]] | None:
    """The policy's leaves of the root ``td`` after the policy ran, and the environment's leaves it replaced
    (to be written into their views: the result holds what the root held, as TorchRL's stacking would).
    ``None`` where the structure is not one the direct rollout handles: other leaf keys than ``keys`` (the
    first step's), leaves that are not plain tensors of batch ``[B]``."""
    B = td.batch_size[0]
    found: dict[Key, torch.Tensor] = {}
    if type(td) is not TensorDict or not _plain_leaves(td, (), found):
        return None
    own: dict[Key, torch.Tensor] = {}
    replaced: dict[Key, torch.Tensor] = {}
    seen = 0
    for key, val in found.items():
        view = views.get(key)
        if view is None:
            if val.dim() == 0 or val.shape[0] != B or val.device != td.device:
                return None
            own[key] = val
        else:
            seen += 1
            if val is not view:
                if val.shape != view.shape or val.dtype != view.dtype:
                    return None
                replaced[key] = val
    if seen != len(views) or (keys is not None and list(own) != keys):
        return None
    return own, replaced


class DirectRollout:
    """``SwarmAvoidanceEnv.rollout`` with auto-reset and no early stop: each step written by the environment
    into the result's :class:`RolloutBuffers`, its finished environments' new episodes into their rows of the
    next root. Any structure the buffers do not hold continues with TorchRL's loop (:meth:`generic_rest`)."""

    def __init__(self, env: SwarmAvoidanceEnv) -> None:
        self.env = env

    @staticmethod
    def applies(env: SwarmAvoidanceEnv, args: dict[str, Any]) -> bool:
        """Whether ``env.rollout(**args)`` (``EnvBase.rollout``'s arguments) takes the direct rollout: auto-reset
        and no early stop, nothing else asked of it (no callback, ``actions``, ``out``, casting or storing
        device, ``set_truncated``; ``tensordict`` None or a plain ``TensorDict`` of the env's batch)."""
        td = args["tensordict"]
        return (args["auto_reset"] and args["break_when_any_done"] is False and not args["break_when_all_done"]
                and all(args[key] is None for key in ("callback", "actions", "out", "storing_device"))
                and not args["auto_cast_to_device"] and not args["set_truncated"] and args["max_steps"] >= 1
                and not env._has_dynamic_specs
                and (td is None or (type(td) is TensorDict and td.batch_size == env.batch_size))
                and env._direct_steps_apply())

    def run(self, T: int, policy: Policy, first: TensorDictBase, contiguous: bool) -> TensorDictBase:
        """The rollout of ``T`` steps from the reset tensordict ``first``, written into ``[B, T]`` buffers."""
        env = self.env
        if type(first) is not TensorDict or first.device != env.device:
            return self.generic_rest([], first, policy, T, contiguous, called=False)
        buffers = RolloutBuffers(first, self._layout(), T, env._native)
        views = buffers.root_views(0)
        for key, view in views.items():
            view.copy_(first.get(key))
        template = first
        own = PolicyKeys()
        carried = {key: val for key, val in leaves(first).items() if key not in views}
        for t in range(T):
            root = build(template, {**views, **carried})
            out = policy(root)
            if out is not root:  # as TorchRL's loop: the policy may return another tensordict
                root.update(out)
            split = split_root(root, views, None if t == 0 else list(own.carried))
            if split is None:  # a structure the buffers do not hold: TorchRL's loop from here
                return self.generic_rest(self._steps_so_far(buffers, own, template, t), root, policy, T - t,
                                         contiguous, called=True)
            mine, replaced = split
            for key, val in replaced.items():
                buffers.replace_root(t, key, val)
            template = root if t == 0 else template
            own.record(mine)
            if buffers.full(t):  # the stage holds K steps: into the result, before step t takes a slot
                buffers.flush(t)
            idx = self._step_into(env._action(root), buffers, t)
            if t < T - 1:
                views, carried = buffers.root_views(t + 1), self._reset_into(template, buffers, t, idx, own)
                if isinstance(carried, TensorDictBase):  # a full reset gave an unusual structure
                    return self.generic_rest(self._steps_so_far(buffers, own, template, t + 1), carried, policy,
                                             T - t - 1, contiguous, called=False)
        buffers.flush(T)
        env._metric = {key: val.clone() for key, val in env._metric.items()}  # not views of the stage
        B = env.batch_size[0]
        result = build(template, {**buffers.root, **own.stacked()}, batch=(B, T))
        nxt = build(self._next_td(buffers.result_step(0)[1]), buffers.next, batch=(B, T))
        result._set_str("next", nxt, validated=True, inplace=False)
        result.refine_names(..., "time")  # as TorchRL's rollout names its result
        return result

    def _layout(self) -> dict[Key, tuple[torch.Size, torch.dtype]]:
        """Shape (after the batch dimension) and dtype of each output of a step, in :data:`STEP_KEYS` order."""
        env = self.env
        n, V = env.n_uavs, env.n_objects
        flag = (torch.Size((1,)), torch.bool)
        shapes = [(torch.Size((n, V, 4, 2)), torch.float32), (torch.Size((n, V)), torch.bool),
                  (torch.Size((env.state_dim,)), torch.float32), flag, flag, flag,
                  (torch.Size((n, 1)), torch.float32), (torch.Size((n, 1)), torch.float32)]
        shapes += [(val.shape[1:], val.dtype) for val in (env._metric[key] for key in METRIC_KEYS)]
        return dict(zip(STEP_KEYS, shapes))

    def _next_td(self, views: dict[Key, torch.Tensor]) -> TensorDict:
        """The ``"next"`` tensordict of a step from its outputs ``views`` (keyed as :data:`STEP_KEYS`)."""
        agents = {key: views[("agents", key)] for key in ("observation", "visible", "individual_reward", "reward")}
        return self.env._pack(agents, {key: views[(key,)] for key in ("state", "done", "terminated", "truncated")},
                              {key: views[("metrics", key)] for key in METRIC_KEYS})

    def _step_into(self, action: torch.Tensor, buffers: RolloutBuffers, t: int) -> torch.Tensor:
        """Step ``t``, its outputs written into its slot of the stage; the running metrics then are the slot's.
        Returns the indices of the environments it finished (int64, in the slot's ``finished`` row)."""
        env, j = self.env, t % buffers.K
        if env._native is not None:
            count = env._native.step_into(action.view(env._agents_bs), env._metric, buffers.slot_outputs[j],
                                          finished=buffers.finished[j])
            env._metric = dict(buffers.slot_metrics[j])  # a dict of its own: the environment may rebind keys
            return buffers.finished[j, :count]
        out = env._advance(action, None)
        outputs = [out[name] for name in OUTPUT_KEYS] + [env._metric[k] for k in METRIC_KEYS]
        for dst, val in zip(buffers.slot_outputs[j], outputs):
            dst.copy_(val)
        env._metric = dict(buffers.slot_metrics[j])
        return buffers.next_views(t)[("done",)].view(-1).nonzero().squeeze(-1)

    def _reset_into(self, template: TensorDict, buffers: RolloutBuffers, t: int, idx: torch.Tensor, own: PolicyKeys
                    ) -> dict[Key, torch.Tensor] | TensorDictBase:
        """New episodes for the environments ``idx`` that step ``t`` finished, written into their rows of the
        root of step ``t + 1`` (step ``t``'s slot, whose outputs there are kept first); the policy's keys to
        carry into that root (or, where a full reset returned a structure the buffers do not hold, that next
        root)."""
        env = self.env
        after = buffers.root_views(t + 1)
        if not idx.numel():
            return own.carried
        # a full reset (every environment at once, at B = 1 every time): TorchRL's path
        if idx.numel() == env.batch_size[0]:
            root = env.maybe_reset(build(template, {**after, **own.carried}))
            split = split_root(root, after, list(own.carried)) if type(root) is TensorDict else None
            if split is None:
                return root
            own.carried, replaced = split
            for key, val in replaced.items():
                buffers.replace_root(t + 1, key, val)
            return own.carried
        buffers.keep_rows(t, idx)
        env._begin_episodes(idx, in_place=True)
        rows = (after[("agents", "observation")], after[("agents", "visible")], after[("state",)])
        if env._native is not None:
            env._native.observe_into(env._metric["steps"], idx, list(rows))
        else:
            for out, val in zip(rows, env._observe_rows(idx, env._metric["steps"])):
                out.index_copy_(0, idx, val)
        cleared = [after[key] for key in (("done",), ("terminated",), ("truncated",), ("agents", "individual_reward"))]
        fill_columns(env._native, cleared, [0.0] * len(cleared), idx, 0)  # what a reset returns there
        own.zero_rows(idx)
        return own.carried

    def _steps_so_far(self, buffers: RolloutBuffers, own: PolicyKeys, template: TensorDict, t: int
                      ) -> list[TensorDictBase]:
        """The first ``t`` steps as the tensordicts TorchRL's loop keeps (copies, as a lazy stack of views
        would keep the whole buffers alive)."""
        buffers.flush(t)
        steps = []
        for s in range(t):
            root, nxt = buffers.result_step(s)
            td = build(template, {**root, **own.steps[s]})
            td._set_str("next", self._next_td(nxt), validated=True, inplace=False)
            steps.append(td.clone())
        return steps

    def generic_rest(self, steps: list[TensorDictBase], root: TensorDictBase, policy: Policy, remaining: int,
                     contiguous: bool, called: bool) -> TensorDictBase:
        """TorchRL's ``_rollout_nonstop`` and stacking, by hand from a running root on (``called``: the
        policy already ran on it), for structures the direct rollout does not hold."""
        env = self.env
        for i in range(remaining):
            if i or not called:
                root.update(policy(root))
            if i == remaining - 1:
                steps.append(env.step(root))
            else:
                td, root = env.step_and_maybe_reset(root)
                steps.append(td)
        result = torch.stack(steps, 1) if contiguous else LazyStackedTensorDict.maybe_dense_stack(steps, 1)
        result.refine_names(..., "time")
        return result
