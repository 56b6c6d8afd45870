"""The direct rollout (``SwarmAvoidanceEnv.rollout`` with auto-reset, written into [B, T] buffers) against
TorchRL's generic ``EnvBase.rollout``: the same tensordict, tensor for tensor, and the same environment after it."""
from __future__ import annotations

import gc
import os
import pickle
from pathlib import Path

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from code_torchrl.envs import SwarmAvoidanceEnv, rollout
from code_torchrl.envs.native import NativeKernel
from code_torchrl.envs.rollout import DirectRollout

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SCENARIOS = {
    "3u2o": dict(n_uavs=3, n_obstacles=2),
    "2u1o_options": dict(n_uavs=2, n_obstacles=1, observe_time=True, reward="min", fov_deg=200.0,
                         leave_arena="terminate", timeout="terminate", r_energy=0.1, max_steps=20),
}


def _policy(n: int, seed: int, own_key: bool):
    """Random actions in [-1.2, 1.2] from a fixed generator; with ``own_key``, also a key of its own."""
    gen = torch.Generator().manual_seed(seed)

    def policy(td: TensorDictBase) -> TensorDictBase:
        B = td.batch_size[0]
        td.set(("agents", "action"), torch.rand(B, n, 1, generator=gen) * 2.4 - 1.2)
        if own_key:
            td.set("hidden", td["metrics", "steps"].float().unsqueeze(-1) * torch.ones(B, 2))
        return td

    return policy


def assert_same(a: TensorDictBase, b: TensorDictBase) -> None:
    """Same type, batch size, names, keys, and every leaf's dtype, device, shape and values."""
    assert type(a) is type(b) and a.batch_size == b.batch_size and a.names == b.names
    keys_a, keys_b = set(a.keys(True)), set(b.keys(True))
    assert keys_a == keys_b
    for key in keys_b:
        x, y = a.get(key), b.get(key)
        if isinstance(y, TensorDictBase):
            assert type(x) is type(y) and x.batch_size == y.batch_size and x.names == y.names, key
            continue
        assert x.dtype == y.dtype and x.device == y.device and x.shape == y.shape, key
        assert x.is_contiguous() == y.is_contiguous(), key
        assert torch.equal(x, y), key


def _pair(backend: str, B: int, scenario: str, seed: int = 4) -> tuple[SwarmAvoidanceEnv, SwarmAvoidanceEnv]:
    return tuple(SwarmAvoidanceEnv(batch_size=B, seed=seed, backend=backend, **SCENARIOS[scenario]) for _ in range(2))


@pytest.mark.parametrize("backend", ["torch", "native"])
@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("B", [1, 5, 64])
@pytest.mark.parametrize("policy_kind", ["own_key", "none"])
def test_direct_rollout_equals_torchrls(backend, scenario, B, policy_kind, request, monkeypatch):
    if backend == "native":
        request.getfixturevalue("native_toolchain")
    monkeypatch.setattr(DirectRollout, "generic_rest", _refuse)  # the direct path all along
    direct, generic = _pair(backend, B, scenario)
    n = SCENARIOS[scenario]["n_uavs"]
    for T in (45, 1, 7):  # episodes end and restart inside; the second rollout starts from a reset again
        if policy_kind == "none":
            torch.manual_seed(T)
            a = direct.rollout(T, auto_reset=True, break_when_any_done=False)
            torch.manual_seed(T)
            b = EnvBase.rollout(generic, T, auto_reset=True, break_when_any_done=False)
        else:
            a = direct.rollout(T, _policy(n, T, True), auto_reset=True, break_when_any_done=False)
            b = EnvBase.rollout(generic, T, _policy(n, T, True), auto_reset=True, break_when_any_done=False)
        assert_same(a, b)
        if T == 45:
            assert int(b["next", "done"].sum()) > B  # partial (and, at B = 1, full) resets happened
    for key in generic._metric:  # the environment is left as TorchRL's rollout leaves it
        assert torch.equal(direct._metric[key], generic._metric[key]), key
        assert direct._metric[key].is_contiguous()
    assert torch.equal(direct.rng.get_state(), generic.rng.get_state())
    td_a, td_b = direct.observe(), generic.observe()
    assert_same(td_a, td_b)


@pytest.mark.parametrize("backend", ["torch", "native"])
@pytest.mark.parametrize("stage_steps", [2, 3])
@pytest.mark.parametrize("B", [1, 5])
def test_direct_rollout_with_a_short_stage_and_a_policy_that_replaces_env_leaves(backend, stage_steps, B, request,
                                                                                  monkeypatch):
    """A stage of 2 or 3 steps (flushed every few steps, its slots reused) and a policy that replaces the
    environment's leaves of the root (the state, every step; the observation on odd steps): the result holds
    what each root held, the outputs what each step returned, as TorchRL's rollout."""
    if backend == "native":
        request.getfixturevalue("native_toolchain")
    monkeypatch.setattr(DirectRollout, "generic_rest", _refuse)
    monkeypatch.setattr(rollout, "MAX_STAGE_STEPS", stage_steps)
    direct, generic = _pair(backend, B, "3u2o", seed=3)

    def policy_for(seed):
        inner = _policy(3, seed, own_key=True)

        def policy(td):
            td = inner(td)
            td.set("state", td["state"] * 2 + 1)
            if int(td["metrics", "steps"].sum()) % 2:
                td.set(("agents", "observation"), td["agents", "observation"] - 3)
            return td

        return policy

    for T in (29, 7, 1):
        a = direct.rollout(T, policy_for(T), auto_reset=True, break_when_any_done=False)
        b = EnvBase.rollout(generic, T, policy_for(T), auto_reset=True, break_when_any_done=False)
        assert_same(a, b)
        if T == 29:
            assert int(b["next", "done"].sum()) > B
    for key in generic._metric:
        assert torch.equal(direct._metric[key], generic._metric[key]), key


@pytest.mark.parametrize("return_contiguous", [True, False, None])
def test_direct_rollout_with_a_tensordict_passed_in(return_contiguous, monkeypatch):
    """A plain tensordict with a key of its own, passed as ``tensordict``; every ``return_contiguous``."""
    monkeypatch.setattr(DirectRollout, "generic_rest", _refuse)
    direct, generic = _pair("torch", 16, "3u2o", seed=9)
    outs = []
    for env in (direct, generic):
        td = env.reset()
        td["extra"] = torch.arange(16.0).unsqueeze(-1)
        run = env.rollout if env is direct else (lambda *a, **k: EnvBase.rollout(generic, *a, **k))
        outs.append(run(30, _policy(3, 0, False), auto_reset=True, break_when_any_done=False, tensordict=td,
                        return_contiguous=return_contiguous))
    assert_same(*outs)


def test_policy_that_changes_its_keys_falls_back_to_torchrls_loop():
    """A policy that adds a key half-way: the direct rollout continues with TorchRL's loop (same result,
    here a lazy stack since the steps' keys differ)."""
    outs = []
    for generic in (False, True):
        env = SwarmAvoidanceEnv(2, 1, batch_size=8, seed=1)
        gen = torch.Generator().manual_seed(0)

        def policy(td):
            td.set(("agents", "action"), torch.rand(8, 2, 1, generator=gen) * 2 - 1)
            if int(td["metrics", "steps"].max()) > 5:
                td.set("late", torch.ones(8))
            return td

        run = (lambda *a, **k: EnvBase.rollout(env, *a, **k)) if generic else env.rollout
        outs.append(run(20, policy, auto_reset=True, break_when_any_done=False))
    a, b = outs
    assert type(a) is type(b) and a.batch_size == b.batch_size
    for key in b.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key


def _refuse(*args, **kwargs):
    raise AssertionError("not the path this test is about")


def test_other_arguments_take_torchrls_rollout(monkeypatch):
    env = SwarmAvoidanceEnv(2, 1, batch_size=4, seed=0)
    monkeypatch.setattr(DirectRollout, "run", _refuse)
    env.rollout(5, break_when_any_done=True)
    env.rollout(5, auto_reset=True, break_when_any_done=False, callback=lambda *a: None)
    env.rollout(5, auto_reset=True, break_when_any_done=False, set_truncated=True)


def _resident_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


huge_pages = pytest.mark.skipif(not rollout.huge_pages_usable(), reason="no transparent huge pages here")


@huge_pages
@pytest.mark.parametrize("dtype", [torch.float32, torch.bool, torch.int64])
def test_huge_page_tensors_behave_like_ordinary_ones(dtype, tmp_path, monkeypatch):
    monkeypatch.setattr(rollout, "HUGE_PAGE_MIN_BYTES", 4 << 20)
    shape = (1024, 60, 3, 40)  # 7.4 MB as bool
    t = rollout.empty_huge(shape, dtype, torch.device("cpu"))
    assert not t.untyped_storage().resizable()  # the mapping, not malloc's memory
    assert t.shape == shape and t.dtype == dtype and t.is_contiguous() and t.data_ptr() % rollout.HUGE_PAGE == 0
    ref = (torch.arange(t.numel()) % 7).reshape(shape).to(dtype)
    t.copy_(ref)
    t[:, 3].fill_(1)
    ref[:, 3] = 1
    assert torch.equal(t, ref) and torch.equal(t.clone(), ref) and torch.equal(t[:, 5], ref[:, 5])
    assert torch.equal(t.to(torch.float64), ref.to(torch.float64)) and t.to("cpu") is t
    assert torch.equal(pickle.loads(pickle.dumps(t)), ref)
    torch.save({"t": t, "view": t[:, 2]}, tmp_path / "t.pt")
    loaded = torch.load(tmp_path / "t.pt")
    assert torch.equal(loaded["t"], ref) and torch.equal(loaded["view"], ref[:, 2])
    shared = rollout.empty_huge(shape, dtype, torch.device("cpu")).copy_(ref).share_memory_()
    assert shared.is_shared() and torch.equal(shared, ref)
    view = t[:, 1]
    del t
    gc.collect()
    assert torch.equal(view, ref[:, 1])  # a view keeps the mapping alive


def test_small_tensors_and_machines_without_huge_pages_get_torch_empty(monkeypatch):
    cpu = torch.device("cpu")
    assert rollout.empty_huge((64, 60, 1), torch.bool, cpu).untyped_storage().resizable()
    monkeypatch.setattr(rollout, "_huge_pages", None)
    monkeypatch.delattr(rollout.mmap, "MADV_HUGEPAGE", raising=False)  # an OS without the advice
    assert not rollout.huge_pages_usable()
    t = rollout.empty_huge((1024, 60, 3, 5, 4, 2), torch.float32, cpu)
    assert t.untyped_storage().resizable() and t.shape == (1024, 60, 3, 5, 4, 2)
    monkeypatch.setattr(rollout, "_huge_pages", None)
    monkeypatch.setattr(rollout, "_THP_MODE", Path("/nonexistent/transparent_hugepage/enabled"))
    assert not rollout.huge_pages_usable()


@huge_pages
def test_memory_of_a_rollout_returns_when_the_result_is_dropped(monkeypatch):
    monkeypatch.setattr(DirectRollout, "generic_rest", _refuse)
    monkeypatch.setattr(rollout, "HUGE_PAGE_MIN_BYTES", 4 << 20)
    env = SwarmAvoidanceEnv(3, 2, batch_size=512, seed=0)
    env.rollout(3, auto_reset=True, break_when_any_done=False)
    gc.collect()
    before = _resident_bytes()
    result = env.rollout(40, auto_reset=True, break_when_any_done=False)
    large = sum(val.numel() * val.element_size() for val in result.values(True, True)
                if val.numel() * val.element_size() >= rollout.HUGE_PAGE_MIN_BYTES)
    assert large > 15e6  # the two observation buffers, 9.8 MB each
    held = _resident_bytes()
    assert held - before > 0.9 * large
    del result
    gc.collect()
    assert held - _resident_bytes() > 0.9 * large


@pytest.mark.usefixtures("native_toolchain")
@pytest.mark.parametrize("B", [5, 64])
def test_compiled_column_writes_equal_index_copy(B, monkeypatch):
    """New episodes' columns written by the compiled put_columns / fill_columns: the same rollouts (direct,
    and TorchRL's through step_and_maybe_reset) as with index_copy_ / index_fill_."""
    outs = []
    for compiled in (True, False):
        if not compiled:
            monkeypatch.setattr(NativeKernel, "put_columns", staticmethod(
                lambda dsts, srcs, idx, dim: [d.index_copy_(dim % d.dim(), idx, s) for d, s in zip(dsts, srcs)]))
            monkeypatch.setattr(NativeKernel, "fill_columns", staticmethod(
                lambda dsts, values, idx, dim: [d.index_fill_(dim % d.dim(), idx, v) for d, v in zip(dsts, values)]))
        env = SwarmAvoidanceEnv(batch_size=B, seed=3, backend="native", **SCENARIOS["3u2o"])
        outs.append((env.rollout(45, _policy(3, 0, True), auto_reset=True, break_when_any_done=False),
                     EnvBase.rollout(env, 45, _policy(3, 1, True), auto_reset=True, break_when_any_done=False),
                     env.observe()))
    for a, b in zip(*outs):
        assert_same(a, b)


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_direct_rollout_refuses_a_non_finite_action(backend, request, monkeypatch):
    """A NaN action half-way: the one-line error of ``env.step``, and the environments not stepped by it."""
    if backend == "native":
        request.getfixturevalue("native_toolchain")
    monkeypatch.setattr(DirectRollout, "generic_rest", _refuse)
    env = SwarmAvoidanceEnv(3, 2, batch_size=8, seed=0, backend=backend)
    seen = []

    def policy(td):
        action = torch.zeros(8, 3, 1)
        if len(seen) == 4:
            action[5, 1] = float("nan")
        seen.append(env._ws.uav_xy.clone())
        return td.set(("agents", "action"), action)

    with pytest.raises(ValueError, match=r"action contains NaN or inf; allowed: finite values in \[-1, 1\]"):
        env.rollout(10, policy, auto_reset=True, break_when_any_done=False)
    assert len(seen) == 5 and torch.equal(env._ws.uav_xy, seen[-1])


@pytest.mark.parametrize("K, T, t0", [(5, 12, 3), (2, 7, 0), (4, 4, 0)])
def test_compiled_step_flush_equals_torch_copies(K, T, t0, native_toolchain):
    """``put_steps`` and ``pack_rows`` compiled against their torch versions (``native=None``): rows of 1 to
    480 bytes and more, both destinations (the second clamped at T), kept rows put back (several steps, in
    any order of rows)."""
    from code_torchrl.envs.native import pack_rows, put_steps

    gen = torch.Generator().manual_seed(K * 100 + T)
    B = 9
    shapes = [((3, 5, 4, 2), torch.float32), ((1,), torch.bool), ((3,), torch.float32), ((), torch.int64),
              ((15,), torch.bool), ((26,), torch.float32), ((40, 8), torch.float32)]

    def data(shape, dtype):
        x = torch.rand(shape, generator=gen) * 10
        return x > 5 if dtype is torch.bool else x.to(dtype)

    srcs = [data((K, B, *shape), dtype) for shape, dtype in shapes]
    marked = [True, True, False, True, True, False, True]
    kept_steps = [t0, t0 + K - 1] if K > 1 else [t0]
    kept = []
    for step in kept_steps:
        idx = torch.randperm(B, generator=gen)[:4]
        rows = [data((B, *shape), dtype) for (shape, dtype), mark in zip(shapes, marked) if mark]
        kept.append((step, idx, rows))
    results = []
    for native in (NativeKernel, None):
        dsts = [torch.zeros((B, T, *shape), dtype=dtype) for shape, dtype in shapes]
        also = [torch.zeros((B, T, *shape), dtype=dtype) if i % 3 else None for i, (shape, dtype) in enumerate(shapes)]
        entries = [(step, idx, pack_rows(native, rows, idx)) for step, idx, rows in kept]
        put_steps(native, dsts, srcs, t0, also, t0 + 1, entries, marked)
        results.append(dsts + [a for a in also if a is not None] + [e[2] for e in entries])
    for a, b in zip(*results):
        assert a.dtype == b.dtype and torch.equal(a, b)
    assert results[0][0][:, t0].ne(0).any()  # something was written
