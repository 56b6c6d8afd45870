"""Fixtures shared by several test modules."""
import warnings

import pytest
import torch


@pytest.fixture
def seeded_quiet_losses():
    """Seed torch and silence TorchRL's "no target network updater" warning: the loss tests
    call losses directly, without the SoftUpdate a training loop attaches."""
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No target network updater")
        yield


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small tensors: one intra-op thread is fastest, and it avoids spinning on a shared CPU."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def native_toolchain_missing() -> str:
    """Why the compiled step (``backend="native"``) cannot be built here, or "" when it can."""
    import shutil

    from code_torchrl.envs.native import ninja_on_path

    missing = [tool for tool, found in (("c++", shutil.which("c++")), ("ninja", ninja_on_path())) if found is None]
    return f"no {' and no '.join(missing)} on PATH: backend='native' cannot be built here" if missing else ""


@pytest.fixture
def native_toolchain():
    """Skip (saying why) where the machine has no C++ compiler or ninja to build the compiled step."""
    reason = native_toolchain_missing()
    if reason:
        pytest.skip(reason)
