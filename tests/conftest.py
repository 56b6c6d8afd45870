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
