"""Shared test settings."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # small models on a busy 2-core machine (pytest -n 2) run much faster without thread
    # contention; a test that needs more threads sets them itself
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
