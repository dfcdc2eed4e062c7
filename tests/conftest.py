"""Fixtures shared by every test module."""

from __future__ import annotations

import pytest
import torch

from tests.fixtures_tiny_run import tiny_run  # noqa: F401  (the session-wide tiny trained run)


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models on a shared 2-core machine run fastest, and steadiest, on one torch thread
    (two OpenMP threads stall badly whenever another process holds a core)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
