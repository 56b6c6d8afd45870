"""The compiled step (``SwarmAvoidanceEnv(backend="native")``): ``native_kernel.cpp``, built on first use.

The batched tensor kernel (``envs/kernel.py``) runs about a hundred tensor operations per
step and copies its batch-last results into batch-first outputs; the compiled kernel steps
each environment in one pass over its few dozen numbers, straight into the outputs
(``docs/performance.md`` has the numbers). Same formulas, same workspace, so everything
else (resets, the state properties, the partial-step mask) is shared with the default
backend; the outputs agree with it to float32 rounding (``tests/test_env_native.py``).

Built with :func:`torch.utils.cpp_extension.load`, which caches the build per source and
machine under ``TORCH_EXTENSIONS_DIR`` (by default ``~/.cache/torch_extensions``) and locks
it against concurrent builds (two training processes starting at once build it once).
Needs a C++ compiler and ninja (a dependency, from the package index; a system one is used
first); the default backend needs neither.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from types import ModuleType

import torch

from .rules import TaskRules
from .specs import METRIC_KEYS
from .workspace import Workspace

#: the step's outputs in the kernel's order (the new metrics follow, in ``METRIC_KEYS`` order)
OUTPUT_KEYS = ("observation", "visible", "state", "done", "terminated", "truncated", "individual_reward", "reward")
SOURCE = Path(__file__).with_name("native_kernel.cpp")
NON_FINITE_ACTION = "SwarmAvoidanceEnv.step: action contains NaN or inf; allowed: finite values in [-1, 1]"
_EXTENSION: ModuleType | None = None


def ninja_on_path() -> str | None:
    """Where ``ninja`` is found for the build, putting the ``ninja`` package's (a dependency) on
    ``PATH`` when there is no system one: torch's builder looks for it on ``PATH`` only, which
    lacks a virtual environment's ``bin/`` when its Python is run without activating it."""
    found = shutil.which("ninja")
    if found is None:
        try:
            import ninja
        except ImportError:
            return None
        os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, os.environ.get("PATH", "")])
        found = shutil.which("ninja")
    return found


def load_extension() -> ModuleType:
    """The compiled module (built the first time on this machine, then loaded from the cache)."""
    global _EXTENSION
    if _EXTENSION is None:
        from torch.utils.cpp_extension import load

        ninja_on_path()
        try:
            _EXTENSION = load(name="code_torchrl_swarm_kernel", sources=[str(SOURCE)],
                              extra_cflags=["-O3", "-ffp-contract=off"], verbose=False)
        except Exception as err:  # noqa: BLE001 (compiler missing, ninja missing, build error: one line either way)
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise RuntimeError(f"SwarmAvoidanceEnv: backend='native' could not be built ({first}); allowed: "
                               "backend='torch', or a machine with a C++ compiler") from None
    return _EXTENSION


def check_native(rules: TaskRules, device: torch.device) -> None:
    """One-line refusal of what the compiled kernel does not do (before anything is built); the env's
    arguments check refuses other devices."""
    if device.type != "cpu":
        raise ValueError(f"NativeKernel: device={str(device)!r} is invalid; allowed: cpu")
    if rules.reward not in ("ave", "min"):
        raise ValueError(f"SwarmAvoidanceEnv: reward={rules.reward!r} is not compiled into backend='native'; "
                         "allowed with it: ave | min (registered reward modes run with backend='torch')")


def put_columns(native: NativeKernel | None, dsts: list[torch.Tensor], srcs: list[torch.Tensor], idx: torch.Tensor,
                dim: int) -> None:
    """``dst.index_copy_(dim, idx, src)`` for each pair: in one call of the compiled kernel where there is one
    (:meth:`NativeKernel.put_columns`), else one by one (the same values)."""
    if native is not None:
        native.put_columns(dsts, srcs, idx, dim)
        return
    for dst, src in zip(dsts, srcs):
        dst.index_copy_(dim, idx, src)


def fill_columns(native: NativeKernel | None, dsts: list[torch.Tensor], values: list[float], idx: torch.Tensor,
                 dim: int) -> None:
    """``dst.index_fill_(dim, idx, value)`` for each pair, as :func:`put_columns`."""
    if native is not None:
        native.fill_columns(dsts, values, idx, dim)
        return
    for dst, value in zip(dsts, values):
        dst.index_fill_(dim, idx, value)


def pack_rows(native: NativeKernel | None, srcs: list[torch.Tensor], idx: torch.Tensor) -> torch.Tensor:
    """The rows ``idx`` of the sources ([B, ...]), packed: ``[k, W]`` bytes, row ``c`` holding environment
    ``idx[c]``'s row of every source in turn (:func:`unpack_rows` reads them back); one compiled call where
    there is one."""
    if native is not None:
        return native.pack_rows(srcs, idx)
    k = idx.numel()
    return torch.cat([src.index_select(0, idx).reshape(k, -1).view(torch.uint8) for src in srcs], 1)


def unpack_rows(packed: torch.Tensor, like: list[torch.Tensor]) -> list[torch.Tensor]:
    """The sources' rows from :func:`pack_rows`'s ``packed``, shaped and typed as the tensors ``like`` ([B, ...])."""
    out, start = [], 0
    for ref in like:
        width = ref[0].numel() * ref.element_size()
        rows = packed[:, start:start + width].clone(memory_format=torch.contiguous_format).view(ref.dtype)
        out.append(rows.view(packed.shape[0], *ref.shape[1:]))
        start += width
    return out


def put_steps(native: NativeKernel | None, dsts: list[torch.Tensor], srcs: list[torch.Tensor], t0: int,
              also: list[torch.Tensor | None] | None = None, also_t0: int = 0,
              kept: list[tuple[int, torch.Tensor, torch.Tensor]] = (), kept_keys: list[bool] | None = None) -> None:
    """``dst[:, t0:t0 + K] = src.transpose(0, 1)`` for each pair, and where ``also`` names a tensor the
    same into its steps from ``also_t0`` on (as many as it holds): ``src`` [K, B, ...] (K steps written
    time-major), the destinations [B, T, ...] (a rollout's result). Then each ``kept`` entry ``(step, idx,
    packed)`` (rows from :func:`pack_rows` of the keys marked in ``kept_keys``) is put
    back into the rows ``idx`` of ``dst[:, step]``. In one call of the compiled kernel where there is one
    (:meth:`NativeKernel.put_steps`), else with ``copy_`` and ``index_copy_`` (the same values)."""
    if native is not None:
        widths = [src[0, 0].numel() * src.element_size() for src in srcs]
        offsets, at = [], 0
        for width, marked in zip(widths, kept_keys or [False] * len(srcs)):
            offsets.append(at if marked else -1)
            at += width if marked else 0
        native.put_steps(dsts, srcs, t0, also or [], also_t0, [e[0] for e in kept], [e[1] for e in kept],
                         [e[2] for e in kept], offsets if kept else [])
        return
    for i, (dst, src) in enumerate(zip(dsts, srcs)):
        dst[:, t0:t0 + src.shape[0]].copy_(src.transpose(0, 1))
        other = None if also is None else also[i]
        if other is not None:
            count = max(0, min(src.shape[0], other.shape[1] - also_t0))
            other[:, also_t0:also_t0 + count].copy_(src[:count].transpose(0, 1))
    marked = [dst for dst, mark in zip(dsts, kept_keys or []) if mark]
    for step, idx, packed in kept:
        for dst, rows in zip(marked, unpack_rows(packed, [dst[:, step] for dst in marked])):
            dst[:, step].index_copy_(0, idx, rows)


class NativeKernel:
    """Steps and observes the environments held in ``ws`` by the rules ``rules``, compiled
    (the interface of :class:`~code_torchrl.envs.kernel.BatchedKernel`)."""

    def __init__(self, rules: TaskRules, ws: Workspace, device: torch.device) -> None:
        check_native(rules, device)
        c = ws.const
        n, m = ws.uav_xy.shape[0], ws.obstacle_xy.shape[0]
        ints = [n, m, ws.n_waypoints, ws.state.shape[0], int(rules.fov_deg < 360), int(rules.reward == "min"),
                int(rules.reward_direction == "target"), int(rules.timeout == "terminate"),
                int(rules.leave_arena == "terminate"), int(rules.absorbing_success), int(rules.observe_time),
                rules.max_steps]
        # float32 constants as the batched kernel holds them (the compiled code rounds each double once)
        inv_arena = ws.inv_arena.view(-1).tolist()
        offsets = ws.heading_offsets.view(-1).tolist()
        floats = [c["range2"].item(), c["cos_half_fov"].item(), c["inv_range"].item(), c["inv_speed_dt"].item(),
                  c["target_r2"].item(), *ws.safety2.view(-1).tolist(), *rules.arena, *inv_arena, rules.r_energy,
                  rules.r_collide, rules.r_target, rules.r_exit, rules.no_pair, c["inv_n"].item(),
                  c["two_pi"].item(), *offsets, -1.0 / rules.max_steps]
        tensors = [ws.objects, ws.heading_plus_pi, ws.heading_unit, ws.arrived, ws.active, ws.turn_scale,
                   ws.step_length, ws.wp_not_last, ws.wp_index, ws.current_wp, ws.waypoints, ws.present,
                   ws.pair_penalty, ws.state]
        self._kernel = load_extension().Kernel(ints, floats, tensors)

    def step(self, action: torch.Tensor, metric: dict[str, torch.Tensor]) -> tuple[dict, dict[str, torch.Tensor]]:
        """Advance every environment by one step with ``action`` [B, n] (finite); the outputs and the new metrics."""
        out = self._kernel.step(action.to(torch.float32).contiguous(), [metric[k] for k in METRIC_KEYS])
        outputs = dict(zip(OUTPUT_KEYS, out[:8]))
        return outputs, dict(zip(METRIC_KEYS, out[8:]))

    def step_into(self, action: torch.Tensor, metric: dict[str, torch.Tensor], outs: list[torch.Tensor],
                  finished: torch.Tensor | None = None) -> int:
        """:meth:`step` written into ``outs`` (the outputs, then the new metrics, in :meth:`step`'s order:
        ``OUTPUT_KEYS``): [B, ...] tensors whose rows are contiguous at any row stride (a slot of a rollout's
        stage). Returns how many environments the step finished, their indices in ``finished`` (int64 [B])
        where given; a ``ValueError``, with nothing changed, where an action is not finite."""
        count = self._kernel.step_into(action.to(torch.float32).contiguous(), [metric[k] for k in METRIC_KEYS],
                                       outs, finished)
        if count < 0:
            raise ValueError(NON_FINITE_ACTION)
        return count

    def observe_into(self, steps: torch.Tensor, idx: torch.Tensor, outs: list[torch.Tensor]) -> None:
        """:meth:`observe` of the environments ``idx``, written into their rows of ``outs`` (observation,
        visibility, state; [B, ...] with contiguous rows at any row stride); the other rows are left alone."""
        self._kernel.observe_into(steps, idx, outs)

    @staticmethod
    def put_columns(dsts: list[torch.Tensor], srcs: list[torch.Tensor], idx: torch.Tensor, dim: int) -> None:
        """``dst.index_copy_(dim, idx, src)`` for each pair, in one call (a new episode's tables: some twenty
        small writes, each costing more in dispatch than in copying)."""
        load_extension().put_columns(dsts, srcs, idx, dim)

    @staticmethod
    def put_steps(dsts: list[torch.Tensor], srcs: list[torch.Tensor], t0: int, also: list[torch.Tensor | None],
                  also_t0: int, kept_steps: list[int], kept_idx: list[torch.Tensor], kept_rows: list[torch.Tensor],
                  kept_offsets: list[int]) -> None:
        """:func:`put_steps`, each environment's K rows copied as one run (torch's strided copy loops once per
        row: several times slower on the rollout's small rows), each source row read once for both
        destinations, and the kept rows put back while the environment's run is in the cache."""
        load_extension().put_steps(dsts, srcs, t0, also, also_t0, kept_steps, kept_idx, kept_rows, kept_offsets)

    @staticmethod
    def pack_rows(srcs: list[torch.Tensor], idx: torch.Tensor) -> torch.Tensor:
        """:func:`pack_rows` in one call."""
        return load_extension().pack_rows(srcs, idx)

    @staticmethod
    def fill_columns(dsts: list[torch.Tensor], values: list[float], idx: torch.Tensor, dim: int) -> None:
        """``dst.index_fill_(dim, idx, value)`` for each pair, in one call."""
        load_extension().fill_columns(dsts, [float(v) for v in values], idx, dim)

    def observe(self, steps: torch.Tensor, idx: torch.Tensor | None = None, compact: bool = False
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Observation [B, n, V, 4, 2], visibility [B, n, V] and state [B, S] of the current state, of every
        environment or of the environments ``idx`` (the other rows zero; with ``compact``, only their k rows)."""
        return tuple(self._kernel.observe(steps, idx, compact))
