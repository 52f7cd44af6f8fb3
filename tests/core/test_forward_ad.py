"""Forward-mode AD (``torch.autograd.forward_ad``) through every loss and readout, on both
paths and on both sides of the dense/window threshold: the tangent equals the reverse-mode
directional derivative."""

from __future__ import annotations

import pytest
import torch
import torch.autograd.forward_ad as fwAD

from hlgauss_torch import C51Loss, HLGaussLoss, TwoHotLoss, native
from hlgauss_torch._backend import THRESHOLDS, native_usable
from hlgauss_torch.native import _loader

pytestmark = pytest.mark.usefixtures("loss_backend")  # native and pure-PyTorch paths

K = 51


@pytest.mark.parametrize(
    "rows", [64, 2 * THRESHOLDS["DENSE_MAX_LOGITS"] // K], ids=["dense", "window"]
)
@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss, C51Loss])
@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_forward_mode_tangent_matches_reverse_mode(cls: type, rows: int, reduction: str) -> None:
    g = torch.Generator().manual_seed(rows)
    loss_fn = cls(-10.0, 10.0, K, reduction=reduction)
    logits = torch.randn(rows, K, generator=g, dtype=torch.float64)
    direction = torch.randn(rows, K, generator=g, dtype=torch.float64)
    if cls is C51Loss:
        target = torch.softmax(torch.randn(rows, K, generator=g, dtype=torch.float64), -1)
    else:
        target = torch.randn(rows, generator=g, dtype=torch.float64) * 5
    with fwAD.dual_level():
        out = loss_fn(fwAD.make_dual(logits, direction), target)
        tangent = fwAD.unpack_dual(out).tangent
    assert tangent is not None
    x = logits.clone().requires_grad_(True)
    cotangent = torch.ones_like(tangent)
    (grad,) = torch.autograd.grad(loss_fn(x, target), x, cotangent)
    expected = (grad * direction).sum(-1) if reduction == "none" else (grad * direction).sum()
    torch.testing.assert_close(tangent, expected, rtol=1e-9, atol=1e-12)


def test_readout_forward_mode_tangent() -> None:
    loss_fn = HLGaussLoss(-10.0, 10.0, K)
    logits = torch.randn(4096, K, dtype=torch.float64)  # the native readout's size
    direction = torch.randn_like(logits)
    with torch.no_grad(), fwAD.dual_level():
        tangent = fwAD.unpack_dual(
            loss_fn.value_from_logits(fwAD.make_dual(logits, direction))
        ).tangent
    p = torch.softmax(logits, -1)
    c = loss_fn.centers.double()
    expected = ((p * direction).sum(-1, keepdim=True) * -p + p * direction) @ c
    assert tangent is not None
    torch.testing.assert_close(tangent, expected)


def test_native_path_is_left_inside_a_dual_level_only() -> None:
    with fwAD.dual_level():
        assert not native_usable("cpu", torch.float32)
    assert native_usable("cpu", torch.float32) == (native.available() and _loader.enabled())
