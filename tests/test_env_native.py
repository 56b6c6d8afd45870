"""The compiled step (``backend="native"``) against the tensor backend, and what it refuses.

``tests/test_env_regression.py`` checks it against the task's rules from random states and
over episodes; here the two backends run the same rollouts with auto-reset side by side, and
the state properties, the partial-step mask and TorchRL's spec check see the same env.
"""
from __future__ import annotations

import os

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from code_torchrl.envs import SwarmAvoidanceEnv
from code_torchrl.envs.rules import REWARD_MODES

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CASES = [
    (3, 2, {}),
    (2, 1, {"reward": "min", "fov_deg": 360.0}),
    (5, 3, {"reward_direction": "original", "r_energy": 0.1, "absorbing_success": True, "observe_time": True,
            "leave_arena": "terminate", "timeout": "terminate", "r_exit": -5.0}),
    (4, 0, {"n_waypoints": 1}),
]


def _pair(n, m, kwargs, B, seed=3):
    return (SwarmAvoidanceEnv(n, m, batch_size=B, seed=seed, backend=backend, **kwargs)
            for backend in ("torch", "native"))


@pytest.mark.usefixtures("native_toolchain")
@pytest.mark.parametrize("B", [1, 7, 64])
@pytest.mark.parametrize("n,m,kwargs", CASES)
def test_rollouts_agree_with_the_tensor_backend(n, m, kwargs, B):
    ref, nat = _pair(n, m, kwargs, B)
    ref.use_scalar_step = False  # at B = 1 compare with the batched kernel too
    gen = torch.Generator()

    def policy(td):
        return td.set(("agents", "action"), torch.rand(B, n, 1, generator=gen) * 2.4 - 1.2)

    gen.manual_seed(1)
    a = ref.rollout(60, policy, auto_reset=True, break_when_any_done=False)
    gen.manual_seed(1)
    b = nat.rollout(60, policy, auto_reset=True, break_when_any_done=False)
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a[key], b[key]
        assert x.dtype == y.dtype and x.shape == y.shape, key
        if x.is_floating_point():
            metres = key[-1] in ("path_length", "min_dist_u2o", "min_dist_u2u", "episode_reward")
            torch.testing.assert_close(y, x, atol=1e-3 if metres else 2e-5, rtol=0, msg=str(key))
        else:
            assert torch.equal(x, y), key
    assert bool(a["next", "done"].any())


@pytest.mark.usefixtures("native_toolchain")
def test_state_properties_and_partial_steps_agree():
    B = 32
    ref, nat = _pair(3, 2, {"n_waypoints": 2}, B, seed=5)
    ta, tb = ref.reset(), nat.reset()
    gen = torch.Generator().manual_seed(2)
    for t in range(20):
        action = torch.rand(B, 3, 1, generator=gen) * 2 - 1
        ta["agents", "action"], tb["agents", "action"] = action, action.clone()
        if t % 4 == 3:  # TorchRL's "_step" mask: the environments marked False stay as they were
            mask = torch.rand(B, generator=gen) < 0.5
            ta["_step"], tb["_step"] = mask, mask.clone()
        ta, tb = ref.step_mdp(ref.step(ta)), nat.step_mdp(nat.step(tb))
        ta.pop("_step", None), tb.pop("_step", None)
        for name in ("uav_pos", "obs_pos", "uav_heading", "waypoints"):
            torch.testing.assert_close(getattr(nat, name), getattr(ref, name), atol=1e-3, rtol=0, msg=name)
        for name in ("arrived", "wp_index", "step_count", "current_waypoint"):
            assert torch.equal(getattr(nat, name), getattr(ref, name)), name
    torch.testing.assert_close(nat.observe()["agents", "observation"], ref.observe()["agents", "observation"],
                               atol=2e-5, rtol=0)


@pytest.mark.usefixtures("native_toolchain")
def test_native_env_passes_torchrls_spec_check():
    check_env_specs(SwarmAvoidanceEnv(3, 2, batch_size=8, seed=0, backend="native"))


def test_bad_backends_are_refused_in_one_line(monkeypatch):
    with pytest.raises(ValueError, match=r"backend='cuda' is invalid; allowed: torch \| native"):
        SwarmAvoidanceEnv(2, 1, backend="cuda")
    name = "native_test_median"
    monkeypatch.setitem(REWARD_MODES, name, lambda r: r.median(-1).values)  # registered for this test only
    with pytest.raises(ValueError, match="is not compiled into backend='native'; allowed with it: ave | min"):
        SwarmAvoidanceEnv(2, 1, reward=name, backend="native")
    with pytest.raises(ValueError, match="backend='native' runs on the CPU"):
        SwarmAvoidanceEnv(2, 1, backend="native", device="meta")


def test_a_machine_without_the_toolchain_gets_one_line(monkeypatch, tmp_path):
    from code_torchrl.envs import native

    monkeypatch.setattr(native, "_EXTENSION", None)  # as on a machine where it was never built:
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))  # no cached build, and no tools to build it
    monkeypatch.setenv("PATH", "")
    with pytest.raises(RuntimeError, match=r"^SwarmAvoidanceEnv: backend='native' could not be built \(.*\); "
                                           r"allowed: backend='torch', or a machine with a C\+\+ compiler$"):
        SwarmAvoidanceEnv(2, 1, backend="native")


def test_ninja_comes_from_the_package_where_the_machine_has_none(monkeypatch, tmp_path):
    """torch's builder looks for ninja on PATH only; the ninja package (a dependency) fills in for a
    machine without a system one, so the compiled step builds with just a C++ compiler."""
    import shutil

    import ninja

    from code_torchrl.envs.native import ninja_on_path

    monkeypatch.setenv("PATH", str(tmp_path))  # a PATH without ninja
    assert shutil.which("ninja") is None
    found = ninja_on_path()
    assert found is not None and found.startswith(ninja.BIN_DIR)
    assert ninja_on_path() == found and os.environ["PATH"].count(ninja.BIN_DIR) == 1  # added once
