"""Every private torch API the package reads is guarded: without it, the safe behaviour.

``hlgauss_torch._autograd`` reads three private torch queries. Each test removes one (as a
torch version without it would) and checks that the losses still compute the right values
and gradients, by the path that is safe without the query.
"""

from __future__ import annotations

import pytest
import torch
from torch.func import vmap

from hlgauss_torch import HLGaussLoss, _autograd, _backend


def _loss_and_grad(
    loss: torch.nn.Module, logits: torch.Tensor, y: torch.Tensor
) -> list[torch.Tensor]:
    x = logits.clone().requires_grad_()
    out = loss(x, y)
    first = torch.autograd.grad(out, x, retain_graph=True)[0]
    second = torch.autograd.grad(out, x)[0]
    return [out.detach(), first, second]


@pytest.mark.parametrize("layout", ["dense", "window"])
def test_without_the_keep_graph_query_saved_buffers_are_copied(
    monkeypatch: pytest.MonkeyPatch, layout: str
) -> None:
    loss = HLGaussLoss(-3.0, 3.0, 41)
    logits, y = torch.randn(64, 41), torch.randn(64)
    with _backend.force(layout):
        expected = _loss_and_grad(loss, logits, y)
        monkeypatch.delattr(torch._C._autograd, "_get_current_graph_task_keep_graph")
        assert not _autograd.may_overwrite_saved()
        got = _loss_and_grad(loss, logits, y)  # a retained graph's second backward agrees
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e)


def test_without_the_functorch_query_the_losses_take_plain_ops(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    loss = HLGaussLoss(-3.0, 3.0, 41, validate_args=False)
    logits, y = torch.randn(5, 8, 41), torch.randn(5, 8)
    expected = torch.stack([loss(logits[i], y[i]) for i in range(5)])
    monkeypatch.delattr(torch._C, "_are_functorch_transforms_active")
    assert _autograd.plain_ops()  # cannot tell, so never a custom Function or a kernel
    assert _backend.pick("hl_gauss", "cpu", torch.float32, 8 * 41, 13) == _backend.DENSE
    torch.testing.assert_close(vmap(loss)(logits, y), expected)


def test_without_the_forward_ad_level_the_losses_take_plain_ops(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # torch's own dual_level needs the counter, so this checks the eager losses: the same
    # values and gradients by the plain differentiable ops, which have a forward derivative
    loss = HLGaussLoss(-3.0, 3.0, 41)
    logits, y = torch.randn(16, 41), torch.randn(16)
    expected = _loss_and_grad(loss, logits, y)
    monkeypatch.delattr(torch.autograd.forward_ad, "_current_level")
    assert _autograd.forward_ad_active()
    assert _backend.pick("two_hot", "cpu", torch.float32, 16 * 41) == _backend.DENSE
    for g, e in zip(_loss_and_grad(loss, logits, y), expected, strict=True):
        torch.testing.assert_close(g, e, rtol=1e-5, atol=1e-7)
