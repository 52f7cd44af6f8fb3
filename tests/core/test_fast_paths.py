"""The dense (small-batch) and window (large-batch) paths of the losses agree with each other
and with an independent float64 reference, whichever path a shape dispatches to."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch
from _reference import hl_gauss_ref, two_hot_ref

from hlgauss_torch import HLGaussLoss, TwoHotLoss, _backend
from hlgauss_torch.support import transformed_edges
from hlgauss_torch.transforms import SymlogTransform

pytestmark = pytest.mark.usefixtures("loss_backend")  # native and pure-PyTorch paths

PATHS = ("dense", "window")


@pytest.fixture(params=PATHS)
def path(request: pytest.FixtureRequest) -> Iterator[str]:
    # the layout at every size, on the pure-PyTorch path and on the native kernels' path
    with _backend.force(request.param):
        yield str(request.param)


def _ce_ref(logits: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    return -(p * torch.log_softmax(logits.double(), -1)).sum(-1)


def _losses() -> list[tuple[str, torch.nn.Module]]:
    edges = transformed_edges(-50.0, 50.0, 41, SymlogTransform())
    return [
        ("hl_uniform", HLGaussLoss(-10.0, 10.0, 51)),
        ("hl_wide_sigma", HLGaussLoss(-10.0, 10.0, 51, sigma_ratio=4.0)),
        ("hl_custom", HLGaussLoss(edges=edges, sigma=0.7)),
        ("hl_truncate", HLGaussLoss(-10.0, 10.0, 51, out_of_range="truncate")),
        ("two_hot_uniform", TwoHotLoss(-10.0, 10.0, 51)),
        ("two_hot_custom", TwoHotLoss(centers=edges[1:])),
    ]


def _reference_probs(name: str, loss: torch.nn.Module, y: torch.Tensor) -> torch.Tensor:
    support = (loss.edges if name.startswith("hl") else loss.centers).double().tolist()
    if name.startswith("hl"):
        mode = "truncate" if "truncate" in name else "clip"
        values = y.tolist()
        if not loss.support.is_uniform:  # the Gaussian lives on the map e_i -> i, sigma in bins
            e = np.asarray(support)
            idx = np.clip(np.searchsorted(e, values, side="right") - 1, 0, len(e) - 2)
            values = [i + (v - e[i]) / (e[i + 1] - e[i]) for v, i in zip(values, idx)]
            support = list(range(len(e)))
        rows = [hl_gauss_ref(v, support, loss.sigma, mode) for v in values]
    else:
        rows = [two_hot_ref(v, support) for v in y.tolist()]
    return torch.tensor(np.stack(rows))


@pytest.mark.parametrize(("name", "loss"), _losses(), ids=[n for n, _ in _losses()])
def test_loss_and_gradient_match_reference(path: str, name: str, loss: torch.nn.Module) -> None:
    g = torch.Generator().manual_seed(0)
    n = 120
    k = loss.num_bins
    logits = (3 * torch.randn(n, k, generator=g)).requires_grad_()
    lo, hi = loss.min_value, loss.max_value
    y = lo + (hi - lo) * (1.4 * torch.rand(n, generator=g) - 0.2)  # some outside
    y[:3] = torch.tensor([lo, hi, float("inf")])
    p = _reference_probs(name, loss, y)
    expected = _ce_ref(logits.detach(), p)
    torch.testing.assert_close(loss(logits, y).double(), expected.mean(), rtol=2e-6, atol=2e-6)
    (grad,) = torch.autograd.grad(loss(logits, y), logits)
    ref_grad = (torch.softmax(logits.detach().double(), -1) - p) / n
    torch.testing.assert_close(grad.double(), ref_grad, rtol=0, atol=2e-7)


@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss])
def test_reductions_weight_mask(path: str, cls: type) -> None:
    g = torch.Generator().manual_seed(1)
    loss = cls(-5.0, 5.0, 31, reduction="none")
    logits = torch.randn(7, 9, 31, generator=g, requires_grad=True)
    y = 6 * torch.randn(7, 9, generator=g)
    w = torch.rand(7, 9, generator=g)
    mask = torch.rand(7, 9, generator=g) > 0.3
    y_nan = torch.where(mask, y, torch.nan)
    w_nan = torch.where(mask, w, torch.inf)
    per = loss(logits, y)
    assert per.shape == (7, 9)
    expected_sum = (per * w * mask).sum()
    loss.reduction = "sum"
    torch.testing.assert_close(loss(logits, y_nan, weight=w_nan, mask=mask), expected_sum)
    loss.reduction = "mean"
    torch.testing.assert_close(loss(logits, y, weight=w), (per * w).mean())
    out = loss(logits, y_nan, weight=w_nan, mask=mask)
    torch.testing.assert_close(out, expected_sum / mask.sum())
    (grad,) = torch.autograd.grad(out, logits)
    assert torch.isfinite(grad).all()
    assert (grad[~mask] == 0).all()
    (ref_grad,) = torch.autograd.grad(expected_sum / mask.sum(), logits)
    torch.testing.assert_close(grad, ref_grad)
    loss.reduction = "none"
    none = loss(logits, y_nan, weight=w_nan, mask=mask)
    torch.testing.assert_close(none, torch.where(mask, per * w, 0.0))


def test_paths_agree_and_gradcheck(path: str) -> None:
    g = torch.Generator().manual_seed(2)
    for loss in (HLGaussLoss(-3.0, 3.0, 21).double(), TwoHotLoss(-3.0, 3.0, 21).double()):
        logits = torch.randn(6, 21, generator=g, dtype=torch.float64, requires_grad=True)
        y = 4 * torch.randn(6, generator=g, dtype=torch.float64)
        for reduction in ("mean", "sum", "none"):
            loss.reduction = reduction
            assert torch.autograd.gradcheck(
                lambda x, f=loss, t=y: f(x, t), (logits,), fast_mode=True
            )


def test_retain_graph_second_backward(path: str) -> None:
    loss = HLGaussLoss(-3.0, 3.0, 21)
    logits = torch.randn(5, 21, requires_grad=True)
    out = loss(logits, torch.randn(5))
    (g1,) = torch.autograd.grad(out, logits, retain_graph=True)
    (g2,) = torch.autograd.grad(out, logits)
    torch.testing.assert_close(g1, g2)


def test_bf16_logits_both_paths(path: str) -> None:
    loss = HLGaussLoss(-3.0, 3.0, 21)
    logits = torch.randn(64, 21).bfloat16().requires_grad_()
    y = torch.randn(64)
    out = loss(logits, y)
    assert out.dtype == torch.float32
    out.backward()
    assert logits.grad is not None and logits.grad.dtype == torch.bfloat16
    ref = loss(logits.detach().float(), y)
    torch.testing.assert_close(out, ref)


def test_nan_target_without_validation_is_nan_not_garbage(path: str) -> None:
    for loss in (
        HLGaussLoss(-3.0, 3.0, 21, validate_args=False),
        TwoHotLoss(-3.0, 3.0, 21, validate_args=False),
    ):
        y = torch.tensor([0.0, float("nan"), 1.0])
        out = loss.__class__.forward(loss, torch.zeros(3, 21), y)
        assert torch.isnan(out)


def test_setting_a_threshold_takes_effect_on_the_next_call() -> None:
    # the one table of sizes: a value set there is the one the next call's choice reads
    saved = dict(_backend.THRESHOLDS)
    try:
        for size in (0, 1 << 40):
            _backend.THRESHOLDS["DENSE_MAX_LOGITS"] = size
            path = _backend.pick("two_hot", "meta", torch.float32, 4096)
            assert path == (_backend.WINDOW if size == 0 else _backend.DENSE), (size, path)
    finally:
        _backend.THRESHOLDS.update(saved)


@_backend.force("window")
def test_window_path_compiles_fullgraph() -> None:
    torch._dynamo.reset()
    loss = HLGaussLoss(-10.0, 10.0, 51, validate_args=False)
    compiled = torch.compile(loss, fullgraph=True)
    logits = torch.randn(16, 51, requires_grad=True)
    y = 12 * torch.randn(16)
    out_c = compiled(logits, y)
    (g_c,) = torch.autograd.grad(out_c, logits)
    out_e = loss(logits, y)
    (g_e,) = torch.autograd.grad(out_e, logits)
    torch.testing.assert_close(out_c, out_e, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(g_c, g_e, rtol=1e-5, atol=1e-7)


@_backend.force("window")
def test_in_place_backward_is_used_only_when_the_graph_is_freed() -> None:
    # The window path reuses its saved log-probabilities as the gradient, except when the
    # graph is retained; then repeated backward passes must agree.
    loss = HLGaussLoss(-3.0, 3.0, 41)
    logits = torch.randn(50, 41, requires_grad=True)
    y = torch.randn(50)
    out = loss(logits, y)
    grads = [torch.autograd.grad(out, logits, retain_graph=True)[0] for _ in range(3)]
    last = torch.autograd.grad(out, logits)[0]  # frees the graph: in-place path
    for g in grads:
        torch.testing.assert_close(g, last)
    with pytest.raises(RuntimeError):  # the graph is gone, as for any autograd graph
        torch.autograd.grad(out, logits)
