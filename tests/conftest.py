"""Shared test configuration."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread_for_sb3(request: pytest.FixtureRequest) -> Iterator[None]:
    """SB3 tests use small networks, which run fastest on one thread (more threads only
    oversubscribe a shared 2-core runner)."""
    if not request.module.__name__.startswith("test_sb3"):
        yield
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
