"""The workspace's padded row stride (``envs/workspace.py``, ``batch_stride``) changes no number: the same
environments with the rows B and B + 16 apart give the same rollouts, bit for bit, with both kernels."""
from __future__ import annotations

import pytest
import torch
from torchrl.envs import EnvBase

from code_torchrl.envs import SwarmAvoidanceEnv, workspace
from test_env_rollout import _policy, assert_same

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_batch_stride_pads_multiples_of_256_only():
    assert [workspace.batch_stride(B) for B in (1, 64, 255, 256, 1000, 1024, 2048)] == [1, 64, 255, 272, 1000, 1040,
                                                                                           2064]


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_padded_rows_give_the_same_rollouts(backend, request, monkeypatch):
    if backend == "native":
        request.getfixturevalue("native_toolchain")
    B = 256
    padded = SwarmAvoidanceEnv(3, 2, batch_size=B, seed=5, backend=backend)
    assert padded._ws.objects.stride(-2) == B + 16
    monkeypatch.setattr(workspace, "batch_stride", lambda B: B)
    dense = SwarmAvoidanceEnv(3, 2, batch_size=B, seed=5, backend=backend)
    assert dense._ws.objects.is_contiguous()
    for T in (40, 25):  # the direct rollout, then TorchRL's loop (env.step, step_and_maybe_reset)
        a = padded.rollout(T, _policy(3, T, True), auto_reset=True, break_when_any_done=False)
        b = dense.rollout(T, _policy(3, T, True), auto_reset=True, break_when_any_done=False)
        assert_same(a, b)
        assert int(b["next", "done"].sum()) > 0
        a = EnvBase.rollout(padded, T, _policy(3, T, False), auto_reset=True, break_when_any_done=False)
        b = EnvBase.rollout(dense, T, _policy(3, T, False), auto_reset=True, break_when_any_done=False)
        assert_same(a, b)
    for key in dense._metric:
        assert torch.equal(padded._metric[key], dense._metric[key]), key
