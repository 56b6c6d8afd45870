"""Partial resets: the reset environments observed apart, the merge of their rows, the column writes.

Each fast path is checked against the path it replaces, exactly (``torch.equal``): the
full observation, TorchRL's ``where`` merge, indexed assignment.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase
from torchrl.envs.utils import _update_during_reset

from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.envs.partial import merge_reset_rows

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _flown(env: SwarmAvoidanceEnv, steps: int) -> SwarmAvoidanceEnv:
    """``env`` after a reset and ``steps`` random steps (a state away from the spawn)."""
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        td["agents", "action"] = torch.rand(*env._action_shape, generator=gen) * 2 - 1
        td = env.step_mdp(env.step(td))
    return env


@pytest.mark.parametrize("B,k", [(64, 1), (64, 8), (256, 3), (256, 32), (1024, 100), (1024, 128)])
def test_reset_rows_observed_apart_equal_the_full_observation(B, k):
    env = _flown(SwarmAvoidanceEnv(3, 2, batch_size=B, seed=4, observe_time=True, fov_deg=200.0), 7)
    idx = torch.randperm(B, generator=torch.Generator().manual_seed(k))[:k].sort().values
    assert env._reset_observer.worthwhile(k)
    env._kernel.prepare_headings()
    obs, visible, state = env._reset_observer.observe(idx, env._metric["steps"])
    env._kernel.prepare_observation()
    full = env._kernel.observe(env._metric["steps"])
    rest = torch.ones(B, dtype=torch.bool)
    rest[idx] = False
    for part, whole in zip((obs, visible, state), full):
        assert part.shape == whole.shape and part.dtype == whole.dtype
        assert torch.equal(part[idx], whole[idx])
        assert not part[rest].any()  # the rows of the other environments are zero


def test_reset_observer_is_used_only_where_it_pays():
    env = SwarmAvoidanceEnv(3, 2, batch_size=1024, seed=0)
    ro = env._reset_observer
    assert [ro.worthwhile(k) for k in (0, 1, 100, 128, 129, 1024)] == [False, True, True, True, False, False]


@pytest.mark.parametrize("B", [5, 64, 256])
def test_partial_reset_merge_equals_torchrls(B):
    """``env.reset`` with a partial ``_reset`` gives what TorchRL's merge gives (two envs in the same state)."""
    fast, slow = (_flown(SwarmAvoidanceEnv(2, 1, batch_size=B, seed=3), 4) for _ in range(2))
    td = fast.reset()
    slow.reset()
    td["agents", "action"] = torch.rand(B, 2, 1, generator=torch.Generator().manual_seed(1))
    td = fast.step_mdp(fast.step(td))
    slow.step(td.clone())
    td["extra"] = torch.arange(B, dtype=torch.float32)  # a key the reset does not return: 0 in the reset rows
    mask = torch.zeros(B, 1, dtype=torch.bool)
    mask[1::3] = True
    before = td.clone()
    merged = fast.reset(td.clone(False).set("_reset", mask), select_reset_only=True)
    reference_in = td.clone(False).set("_reset", mask)
    out = slow._reset(reference_in.select("_reset"))
    slow._complete_done(slow.full_done_spec, out)
    reference = _update_during_reset(out, reference_in, slow.reset_keys)
    assert "_reset" not in merged.keys() and "_reset" not in reference.keys()
    assert set(merged.keys(True, True)) == set(reference.keys(True, True))
    for key in reference.keys(True, True):
        assert merged[key].dtype == reference[key].dtype and torch.equal(merged[key], reference[key]), key
    rows = mask.squeeze(-1)
    assert not merged["extra"][rows].any() and not merged["agents", "action"][rows].any()
    assert torch.equal(merged["extra"][~rows], before["extra"][~rows])
    assert not torch.equal(merged["agents", "observation"][rows], before["agents", "observation"][rows])
    # new tensors are handed out: the running tensordict's tensors keep their values
    assert (td == before).all()


def test_merge_declines_structures_it_does_not_handle():
    B = 4
    mask = torch.tensor([[True], [False], [False], [True]])
    running = TensorDict({"a": torch.zeros(B, 2), "_reset": mask}, batch_size=[B])
    assert not merge_reset_rows(running, TensorDict({"a": torch.ones(B, 2, dtype=torch.float64)}, batch_size=[B]))
    assert not merge_reset_rows(running, TensorDict({"b": torch.ones(B)}, batch_size=[B]))  # key only in the reset
    assert "_reset" in running.keys()  # nothing was changed
    assert merge_reset_rows(running, TensorDict({"a": torch.ones(B, 2)}, batch_size=[B]))
    assert torch.equal(running["a"], mask.float().expand(B, 2)) and "_reset" not in running.keys()


def test_column_writes_equal_indexed_assignment():
    """A partial reset writes the new episodes with ``index_copy_`` / ``index_fill_``; the state is
    the one indexed assignment (the full reset's path) gives."""
    B, idx = 12, torch.tensor([0, 3, 4, 10])
    a = _flown(SwarmAvoidanceEnv(3, 2, batch_size=B, seed=6, n_waypoints=2), 5)
    b = _flown(SwarmAvoidanceEnv(3, 2, batch_size=B, seed=6, n_waypoints=2), 5)
    t = a._spawn.draw_all(idx.numel())
    a._spawn.write(t, idx)
    ws, rules = b._ws, b.rules
    cols = idx.tolist()
    for j, col in enumerate(cols):  # the slice path, one column at a time
        one = {key: val[..., j:j + 1] for key, val in t.items()}
        b._spawn.write(one, slice(col, col + 1))
    for name in ("objects", "start", "heading_plus_pi", "waypoints", "wp_index", "current_wp", "arrived", "active",
                 "turn_scale", "step_length", "present", "pair_penalty", "wp_not_last", "obstacle_vel", "state"):
        assert torch.equal(getattr(a._ws, name), getattr(ws, name)), name
    assert rules is b.rules


@pytest.mark.parametrize("backend", ["torch", "native"])
@pytest.mark.parametrize("B", [1, 5, 64, 256])
def test_step_and_maybe_reset_equals_torchrls(backend, B, request):
    """The direct step-and-reset of ``env.rollout`` and the collectors gives, step after step, the
    tensordicts TorchRL's generic ``EnvBase.step_and_maybe_reset`` gives (two envs, same seed)."""
    if backend == "native":
        request.getfixturevalue("native_toolchain")
    direct, generic = (SwarmAvoidanceEnv(3, 2, batch_size=B, seed=4, backend=backend) for _ in range(2))
    gen = torch.Generator().manual_seed(0)
    ta, tb = direct.reset(), generic.reset()
    resets = 0
    for _ in range(70):
        action = torch.rand(B, 3, 1, generator=gen) * 2 - 1
        ta["agents", "action"], tb["agents", "action"] = action, action.clone()
        out_a, ta = direct.step_and_maybe_reset(ta)
        out_b, tb = EnvBase.step_and_maybe_reset(generic, tb)
        resets += int(out_a["next", "done"].sum())
        for x, y in ((out_a, out_b), (ta, tb)):
            assert set(x.keys(True, True)) == set(y.keys(True, True))
            for key in y.keys(True, True):
                assert x[key].dtype == y[key].dtype and torch.equal(x[key], y[key]), key
    assert resets > B  # partial (and, at B = 1, full) resets happened


def test_step_and_maybe_reset_keeps_other_keys_like_torchrl():
    """A key the policy adds is carried to the next root and zeroed in the reset rows, as TorchRL does."""
    B = 64
    direct, generic = (SwarmAvoidanceEnv(2, 1, batch_size=B, seed=2) for _ in range(2))
    ta, tb = direct.reset(), generic.reset()
    zeroed = False
    for step in range(25):
        for td in (ta, tb):
            td["agents", "action"] = torch.full((B, 2, 1), 0.3)
            td["hidden"] = torch.full((B, 4), float(step + 1))
        out_a, ta = direct.step_and_maybe_reset(ta)
        out_b, tb = EnvBase.step_and_maybe_reset(generic, tb)
        for key in tb.keys(True, True):
            assert torch.equal(ta[key], tb[key]), key
        zeroed = zeroed or bool((ta["hidden"] == 0).any())
    assert zeroed  # some environments were reset
