"""Which calls take the native kernels, and that the kernel paths agree with the PyTorch
paths (forced with ``_backend.force``) on losses, gradients and their reuse."""

from __future__ import annotations

import pytest
import torch
from _native_reference import (
    ref_expected_value,
    requires_kernels,
)
from torch import Tensor

from hlgauss_torch import HLGaussLoss, TwoHotLoss, _backend, native
from hlgauss_torch import functional as F
from hlgauss_torch._backend import THRESHOLDS
from hlgauss_torch.native import _ops as kernels

pytestmark = requires_kernels


def _usable(t: torch.Tensor) -> bool:
    return _backend.native_usable(t.device.type, t.dtype)


def test_kernels_apply_to_cpu_float32_and_float64_outside_transforms() -> None:
    x = torch.zeros(4, 5)
    assert _usable(x)
    assert _usable(x.double())
    assert not _usable(x.half())  # losses upcast first; the kernel takes float32/64
    assert not _usable(x.to(torch.bfloat16))
    with _backend.force(native=False):
        assert not _usable(x)
        assert native.info()["enabled"] is False

    seen = []

    def f(t: torch.Tensor) -> torch.Tensor:
        seen.append(_usable(t))
        return t.sum()

    torch.func.vmap(f)(torch.zeros(3, 4))
    assert seen == [False]  # under torch.func transforms the pure-PyTorch path is used


def test_functional_losses_take_the_kernel_path_for_their_size(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[str] = []
    names = ("cross_entropy", "probs_cross_entropy", "hl_gauss_cross_entropy")
    for name in (*names, "row_target_cross_entropy"):
        original = getattr(kernels, name)

        def spy(*args: object, _f: object = original, _n: str = name, **kw: object) -> object:
            calls.append(_n)
            return _f(*args, **kw)  # type: ignore[operator]

        monkeypatch.setattr(kernels, name, spy)
    edges = torch.linspace(-1.0, 1.0, 12)
    small, large = torch.zeros(4, 11), torch.zeros(THRESHOLDS["NATIVE_MIN_LOGITS"] // 11 + 1, 11)
    huge = torch.zeros(THRESHOLDS["NATIVE_ROW_MAX_LOGITS"] // 11 + 1, 11)
    for logits in (small, large, huge):
        y = torch.zeros(logits.shape[0])
        F.hl_gauss_loss(logits, y, edges, sigma=0.1)
        F.two_hot_loss(logits, y, edges[1:])
        F.cross_entropy_with_probs(logits, torch.full(logits.shape, 1 / 11))
    # HL-Gauss and Two-Hot build their targets in the kernel's rows (HL-Gauss takes its window
    # edges first from NATIVE_ROW_MAX_LOGITS); a CE against given probabilities needs the
    # native kernel only from NATIVE_MIN_LOGITS
    row = "row_target_cross_entropy"
    probs = "probs_cross_entropy"
    small_calls, large_calls = [row, row], [row, row, probs]
    assert calls == [*small_calls, *large_calls, "hl_gauss_cross_entropy", row, probs]


def test_expected_value_takes_the_kernel_only_without_a_gradient(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls = {"n": 0}
    original = kernels.softmax_expectation

    def spy(logits: Tensor, centers: Tensor) -> Tensor:
        calls["n"] += 1
        return original(logits, centers)

    monkeypatch.setattr(kernels, "softmax_expectation", spy)
    centers = torch.linspace(0.0, 100.0, 51)
    big = torch.randn(64, 2, 51)  # from NATIVE_EXPECTED_MIN_LOGITS
    assert big.numel() >= THRESHOLDS["NATIVE_EXPECTED_MIN_LOGITS"]
    got = F.value_from_logits(big, centers)
    assert calls["n"] == 1 and got.shape == (64, 2)
    torch.testing.assert_close(got.double(), ref_expected_value(big, centers), rtol=0, atol=2e-4)
    F.value_from_logits(big.to(torch.bfloat16), centers)  # computed in float32, natively
    assert calls["n"] == 2
    F.value_from_logits(torch.randn(1, 2, 51), centers)  # small: softmax and matmul
    assert calls["n"] == 2
    leaf = big.clone().requires_grad_()
    value = F.value_from_logits(leaf, centers)  # a gradient is needed: the autograd path
    assert calls["n"] == 2 and value.requires_grad
    (grad,) = torch.autograd.grad(value.sum(), leaf)
    x64 = big.double().requires_grad_()
    (ref_grad,) = torch.autograd.grad(ref_expected_value(x64, centers).sum(), x64)
    torch.testing.assert_close(grad.double(), ref_grad, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        F.value_from_logits(leaf, centers)
    assert calls["n"] == 3


@pytest.mark.parametrize(
    "make", [lambda: HLGaussLoss(-10.0, 10.0, 51), lambda: TwoHotLoss(-10.0, 10.0, 51)]
)
@pytest.mark.parametrize("shape", [(32, 51), (300, 7, 51)])
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_losses_agree_across_backends(make, shape: tuple[int, ...], reduction: str) -> None:  # type: ignore[no-untyped-def]
    loss = make()
    loss.reduction = reduction
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(shape, generator=g)
    y = 12 * torch.randn(shape[:-1], generator=g)  # some outside the support
    weight = torch.rand(shape[:-1], generator=g)
    mask = torch.rand(shape[:-1], generator=g) > 0.2
    results = []
    for enabled in (True, False):
        with _backend.force(native=enabled):
            x = logits.clone().requires_grad_()
            out = loss(x, y, weight=weight, mask=mask)
            (grad,) = torch.autograd.grad(out.sum(), x)
            results.append((out, grad))
    (o_n, g_n), (o_t, g_t) = results
    torch.testing.assert_close(o_n, o_t, rtol=2e-6, atol=2e-6)
    torch.testing.assert_close(g_n, g_t, rtol=2e-6, atol=1e-7)


def test_retained_graphs_and_non_contiguous_inputs_match_the_pytorch_path() -> None:
    base = torch.randn(51, 30, requires_grad=True)
    logits = base.t()  # (30, 51), not contiguous
    loss = HLGaussLoss(-5.0, 5.0, 51)
    y = 4 * torch.randn(30)
    out = loss(logits, y)
    grads = [torch.autograd.grad(out, base, retain_graph=True)[0] for _ in range(2)]
    assert torch.equal(grads[0], grads[1])
    with _backend.force(native=False):
        ref = loss(logits, y)
        (ref_grad,) = torch.autograd.grad(ref, base)
    torch.testing.assert_close(out, ref)
    torch.testing.assert_close(grads[0], ref_grad)


@pytest.mark.parametrize("path", ["row_target", "window_edges"])
@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_upstream_gradients_and_reuse_of_the_forward_gradient(reduction: str, path: str) -> None:
    # The fused path computes the gradient for g = 1 in the forward; the backward scales it.
    # "native_edges": HL-Gauss's large-batch path, window edges, then torch's erf
    with _backend.force("native_edges" if path == "window_edges" else "default"):
        loss = HLGaussLoss(-5.0, 5.0, 51, reduction=reduction)
        n = THRESHOLDS["NATIVE_MIN_LOGITS"] // 51 + 3
        g = torch.Generator().manual_seed(1)
        logits = torch.randn(n, 51, generator=g)
        y = 4 * torch.randn(n, generator=g)
        upstream = torch.rand(n, generator=g) if reduction == "none" else torch.tensor(0.3)

        def grads(enabled: bool) -> list[torch.Tensor]:
            with _backend.force(native=enabled):
                x = logits.clone().requires_grad_()
                out = loss(x, y)
                first = torch.autograd.grad(out, x, upstream, retain_graph=True)[0]
                second = torch.autograd.grad(out, x, upstream, retain_graph=True)[0]
                last = torch.autograd.grad(out, x, upstream)[0]  # frees the graph: no copy
                return [first, second, last]

        # the row path's float32 erf is the kernels' own (within 6e-8 of the truth, as PyTorch's
        # is), so its target differs from PyTorch's by float32 rounding; the window-edges path
        # takes PyTorch's erf and agrees more closely
        atol = 1e-7 if path == "row_target" else 1e-8
        for got, ref in zip(grads(True), grads(False), strict=True):
            torch.testing.assert_close(got, ref, rtol=1e-5, atol=atol)
        native_grads = grads(True)  # the three calls of one graph agree exactly
        assert torch.equal(native_grads[0], native_grads[1])
        assert torch.equal(native_grads[0], native_grads[2])


def test_create_graph_gives_gradients_that_differentiate_like_the_pure_path() -> None:
    loss = HLGaussLoss(-10.0, 10.0, 51)
    logits = torch.randn(32, 51, requires_grad=True)
    y = 8 * torch.rand(32) - 4
    v = torch.randn(32, 51)
    (expected,) = torch.autograd.grad(loss(logits, y), logits)
    (grad,) = torch.autograd.grad(loss(logits, y), logits, create_graph=True)
    torch.testing.assert_close(grad, expected, rtol=0, atol=0)  # the kernel's gradient itself
    (hvp,) = torch.autograd.grad((grad * v).sum(), logits)
    with _backend.force(native=False):
        (grad,) = torch.autograd.grad(loss(logits, y), logits, create_graph=True)
        (hvp_torch,) = torch.autograd.grad((grad * v).sum(), logits)
    torch.testing.assert_close(hvp, hvp_torch, rtol=1e-5, atol=1e-8)
