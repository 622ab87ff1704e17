"""Fixtures shared by the model tests."""

import pytest
import torch


@pytest.fixture
def one_torch_thread():
    """The CPU is shared: tiny forward passes run faster on one thread than fighting over two."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
