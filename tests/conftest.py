"""Shared pytest fixtures."""
import pytest
import torch


@pytest.fixture
def float64():
    """Run a test in float64 (round trips checked to 1e-9), restoring the default dtype after."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)
