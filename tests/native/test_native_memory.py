"""Peak memory of the native losses: the gradient and little more."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from _native_reference import (
    peak_bytes,
    requires_kernels,
)

from hlgauss_torch import HLGaussLoss, TwoHotLoss
from hlgauss_torch import functional as F
from hlgauss_torch._backend import THRESHOLDS

pytestmark = requires_kernels


@pytest.mark.parametrize("make", [HLGaussLoss, TwoHotLoss], ids=["hl_gauss", "two_hot"])
@pytest.mark.parametrize("shape", [(32, 51), (4096, 101)])
def test_peak_memory_is_the_gradient_and_little_more(make: Any, shape: tuple[int, int]) -> None:
    """At most 1.5x the logits' bytes during forward + backward, at any size."""
    loss = make(-10.0, 10.0, shape[1])
    logits = torch.randn(*shape, requires_grad=True)
    y = 12 * torch.rand(shape[0]) - 6

    def step() -> None:
        loss(logits, y).backward()
        logits.grad = None

    peak = peak_bytes(step)
    size = logits.numel() * logits.element_size()
    assert size <= peak <= 1.5 * size, peak / size  # the gradient itself is 1.0x


def test_peak_memory_of_a_probability_target_from_the_native_threshold() -> None:
    # from NATIVE_MIN_LOGITS the given probabilities are read as they are (no scaled copy);
    # below it PyTorch's log_softmax autograd is faster and keeps its log-probabilities
    n = THRESHOLDS["NATIVE_MIN_LOGITS"] // 51 + 1
    logits = torch.randn(n, 51, requires_grad=True)
    p = torch.softmax(torch.randn(n, 51), -1)

    def step() -> None:
        F.cross_entropy_with_probs(logits, p).backward()
        logits.grad = None

    size = logits.numel() * logits.element_size()
    assert peak_bytes(step) <= 1.05 * size
