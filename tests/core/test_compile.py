"""torch.compile(fullgraph=True) matches eager for every loss.

Compilation is slow (seconds per graph), so each loss is compiled once, on tiny shapes, and
the one compiled function is checked on forward value and logits gradient."""

from __future__ import annotations

import pytest
import torch

from hlgauss_torch import C51Loss, HLGaussLoss, TwoHotLoss

pytestmark = pytest.mark.slow


def _check(fn, *args) -> None:  # type: ignore[no-untyped-def]
    logits = args[0]
    eager = fn(*args)
    (g_eager,) = torch.autograd.grad(eager, logits)
    torch._dynamo.reset()
    compiled = torch.compile(fn, fullgraph=True)
    out = compiled(*args)
    (g_comp,) = torch.autograd.grad(out, logits)
    torch.testing.assert_close(out, eager, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(g_comp, g_eager, rtol=1e-6, atol=1e-7)


def test_compile_hl_gauss() -> None:
    torch.manual_seed(0)
    loss_fn = HLGaussLoss(-5.0, 5.0, 41)  # 41 bins > the 6-sigma window: the sparse path
    logits = torch.randn(3, 2, 41, requires_grad=True)
    target = torch.tensor([[-9.0, -5.0], [0.3, 1e30], [4.99, float("inf")]])
    mask = torch.tensor([[True, True], [False, True], [True, True]])
    _check(lambda x, t, m: loss_fn(x, t, mask=m), logits, target, mask)


def test_compile_two_hot() -> None:
    torch.manual_seed(1)
    loss_fn = TwoHotLoss(-5.0, 5.0, 11)
    logits = torch.randn(4, 11, requires_grad=True)
    target = torch.tensor([-7.0, 5.0, 0.25, 3.3]).unsqueeze(-1)
    w = torch.rand(4)
    _check(lambda x, t, ww: loss_fn(x, t, weight=ww), logits, target, w)


def test_compile_c51_with_projection() -> None:
    torch.manual_seed(2)
    loss_fn = C51Loss(-5.0, 5.0, 11)

    def step(x, q, r, g, d):  # type: ignore[no-untyped-def]
        return loss_fn(x, loss_fn.project(q, r, g, d))

    logits = torch.randn(5, 11, requires_grad=True)
    q = torch.softmax(torch.randn(5, 11), -1)
    r = torch.tensor([0.0, 1.0, -30.0, 30.0, 0.5])
    g = torch.tensor([1.0, 0.99, 0.9, 0.5, 0.0])
    d = torch.tensor([0.0, 0.0, 1.0, 0.0, 1.0])
    _check(step, logits, q, r, g, d)
