"""Shared test configuration."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import torch

from hlgauss_torch import _backend, native

BACKENDS = ("native", "torch")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--slow",
        action="store_true",
        help="also run the large budgets (tests/core/test_differential.py's many more cases)",
    )


@pytest.fixture(scope="module", params=BACKENDS)
def loss_backend(request: pytest.FixtureRequest) -> str:
    """Runs a module's tests once with the native kernels and once with pure PyTorch
    (modules opt in with ``pytestmark = pytest.mark.usefixtures("loss_backend")``)."""
    if request.param == "native" and not native.available():
        if os.environ.get("HLGAUSS_REQUIRE_NATIVE") == "1":
            pytest.fail(f"native kernels required but not loaded: {native.info()['reason']}")
        pytest.skip(f"native kernels not loaded: {native.info()['reason']}")
    return str(request.param)


@pytest.fixture(autouse=True)
def _apply_loss_backend(request: pytest.FixtureRequest) -> Iterator[None]:
    """Every test starts with the native path on (the default), or with the backend of its
    module's ``loss_backend`` parameter, and leaves the setting as it found it."""
    backend = "native"
    if "loss_backend" in request.fixturenames:
        backend = request.getfixturevalue("loss_backend")
    with _backend.force(native=backend == "native"):
        yield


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
