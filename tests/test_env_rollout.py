"""The direct rollout (``SwarmAvoidanceEnv.rollout`` with auto-reset, written into [B, T] buffers) against
TorchRL's generic ``EnvBase.rollout``: the same tensordict, tensor for tensor, and the same environment after it."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from code_torchrl.envs import SwarmAvoidanceEnv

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
    monkeypatch.setattr(SwarmAvoidanceEnv, "_generic_rest", _refuse)  # the direct path all along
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


@pytest.mark.parametrize("return_contiguous", [True, False, None])
def test_direct_rollout_with_a_tensordict_passed_in(return_contiguous, monkeypatch):
    """A plain tensordict with a key of its own, passed as ``tensordict``; every ``return_contiguous``."""
    monkeypatch.setattr(SwarmAvoidanceEnv, "_generic_rest", _refuse)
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
    monkeypatch.setattr(SwarmAvoidanceEnv, "_direct_rollout", _refuse)
    env.rollout(5, break_when_any_done=True)
    env.rollout(5, auto_reset=True, break_when_any_done=False, callback=lambda *a: None)
    env.rollout(5, auto_reset=True, break_when_any_done=False, set_truncated=True)
