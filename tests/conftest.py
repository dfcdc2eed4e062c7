"""Fixtures shared by every test module."""

from __future__ import annotations

import pytest
import torch

from tests.fixtures_tiny_run import tiny_run  # noqa: F401  (the session-wide tiny trained run)


@pytest.fixture(autouse=True, scope="session")
def isolated_decoder_cache(tmp_path_factory):
    """No test reads or writes the user's decoder cache (``decoders.cache``): every test sees its own."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("EVA_LAB_DECODER_CACHE", str(tmp_path_factory.mktemp("decoder-cache")))
        yield


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models on a shared 2-core machine run fastest, and steadiest, on one torch thread
    (two OpenMP threads stall badly whenever another process holds a core)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
