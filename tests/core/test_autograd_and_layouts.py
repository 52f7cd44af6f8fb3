"""Column-major target probabilities, a meta-gradient, torch.func's errors, tracing, no-grad
work and the pure path's edge values, on both backends and on both sides of the backend
thresholds (every loss's layouts, weight gradients, second derivatives and torch.func
transforms at every size are in test_differential.py).

References are float64 plain autograd: ``CE = -sum_i p_i log_softmax(l)_i`` against the
target distribution (``transform_to_probs``, tested on its own against mpmath elsewhere),
reduced with ``weight`` and ``mask`` as documented.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import pytest
import torch
from _helpers import backend_independent
from torch import Tensor

from benchmarks._common import cpu_peak_bytes
from hlgauss_torch import C51Loss, HLGaussLoss, TwoHotLoss, native
from hlgauss_torch import functional as F
from hlgauss_torch._backend import THRESHOLDS

pytestmark = pytest.mark.usefixtures("loss_backend")

K = 51
# rows of K = 51 logits above NATIVE_MIN_LOGITS (16K) and DENSE_MAX_LOGITS (64K)
ABOVE_NATIVE = THRESHOLDS["NATIVE_MIN_LOGITS"] // K + 1
ABOVE_DENSE = THRESHOLDS["DENSE_MAX_LOGITS"] // K + 1
KINDS = ("hl_gauss", "two_hot", "c51")


def _loss(kind: str, reduction: str = "mean", **kw: Any) -> Any:
    make = {"hl_gauss": HLGaussLoss, "two_hot": TwoHotLoss, "c51": C51Loss}[kind]
    return make(-5.0, 5.0, K, reduction=reduction, **kw)


def _target(kind: str, loss_fn: Any, n: int, g: torch.Generator) -> tuple[Tensor, Tensor]:
    """The loss's second argument and its target probabilities in float64."""
    y = 12 * torch.rand(n, generator=g) - 6
    if kind != "c51":
        return y, loss_fn.transform_to_probs(y).double()
    q = torch.softmax(torch.randn(n, K, generator=g), -1)
    p = loss_fn.project(q, y, 0.9, torch.zeros(n, dtype=torch.bool))
    return p, p.double()


def _ref(
    logits: Tensor,
    p: Tensor,
    reduction: str,
    weight: Tensor | None = None,
    mask: Tensor | None = None,
) -> Tensor:
    ce = -(torch.where(p > 0, torch.log_softmax(logits, -1), 0.0) * p).sum(-1)
    if weight is not None:
        ce = ce * weight
    if mask is not None:
        ce = torch.where(mask, ce, 0.0)
    if reduction == "none":
        return ce
    if reduction == "sum":
        return ce.sum()
    return ce.sum() / (mask.sum().clamp_min(1) if mask is not None else ce.numel())


def _close(actual: Tensor, expected: Tensor, rtol: float = 3e-5) -> None:
    scale = float(expected.abs().max())
    torch.testing.assert_close(actual.double(), expected.double(), rtol=0, atol=rtol * scale)


# --------------------------------------------------------------------------------------------
# column-major target probabilities (the losses' layouts and a weight's gradient at every size
# are in test_differential.py's grid)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("reduction", ["mean", "none"])
@pytest.mark.parametrize("rows", [8, ABOVE_NATIVE])
def test_cross_entropy_with_transposed_probabilities(rows: int, reduction: str) -> None:
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(rows, K, generator=g)
    p = torch.softmax(torch.randn(K, rows, generator=g), 0).t()
    out = F.cross_entropy_with_probs(logits, p, reduction=reduction)  # type: ignore[arg-type]
    _close(out, _ref(logits.double(), p.double(), reduction))


# --------------------------------------------------------------------------------------------
# second derivatives through a training step
# --------------------------------------------------------------------------------------------


def _mlp(params: list[Tensor], x: Tensor) -> Tensor:
    w1, b1, w2, b2 = params
    return torch.tanh(x.to(w1.dtype) @ w1 + b1) @ w2 + b2


@pytest.mark.parametrize("batch", [16, ABOVE_DENSE])
@pytest.mark.parametrize("kind", KINDS)
def test_maml_meta_gradient_matches_float64_autograd(kind: str, batch: int) -> None:
    """One inner SGD step through the loss, then the meta-gradient of the adapted loss."""
    g = torch.Generator().manual_seed(7)
    loss_fn = _loss(kind)
    x = torch.randn(batch, 4, generator=g)
    second, p = _target(kind, loss_fn, batch, g)
    shapes = [(4, 8), (8,), (8, K), (K,)]
    init = [0.5 * torch.randn(s, generator=g) for s in shapes]

    def meta_gradient(params: list[Tensor], loss: Callable[[Tensor], Tensor]) -> list[Tensor]:
        inner = torch.autograd.grad(loss(_mlp(params, x)), params, create_graph=True)
        adapted = [w - 0.5 * gw for w, gw in zip(params, inner)]
        return list(torch.autograd.grad(loss(_mlp(adapted, x)), params))

    params = [w.clone().requires_grad_() for w in init]
    ours = meta_gradient(params, lambda out: loss_fn(out, second))
    params64 = [w.double().requires_grad_() for w in init]
    expected = meta_gradient(params64, lambda out: _ref(out, p, "mean"))
    for a, e in zip(ours, expected):
        _close(a, e, 1e-4)


# --------------------------------------------------------------------------------------------
# torch.func
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rows", [8, ABOVE_DENSE])
@pytest.mark.parametrize("kind", ["hl_gauss", "two_hot"])
def test_vmap_with_validate_args_says_what_to_pass(kind: str, rows: int) -> None:
    loss_fn = _loss(kind)  # validate_args=True: a NaN check that branches on the data
    logits, y = torch.randn(2, rows, K), torch.randn(2, rows)
    with pytest.raises(RuntimeError, match="validate_args=False"):
        torch.func.vmap(loss_fn)(logits, y)


# --------------------------------------------------------------------------------------------
# tracing
# --------------------------------------------------------------------------------------------


def _trace(f: Callable[..., Tensor], *example: Tensor) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings (shapes recorded as constants)
        return torch.jit.trace(f, example, check_trace=False)


@pytest.mark.parametrize(
    "rows", [8, THRESHOLDS["NATIVE_EXPECTED_MIN_LOGITS"] // K + 1, ABOVE_NATIVE]
)
def test_traced_readouts_and_losses_match_eager(rows: int) -> None:
    """Traced on one input and run on another: nothing of the trace's own values is kept."""
    g = torch.Generator().manual_seed(5)
    a, b = torch.randn(rows, K, generator=g), torch.randn(rows, K, generator=g)
    y = torch.randn(rows, generator=g)
    hl, th, c51 = _loss("hl_gauss"), _loss("two_hot"), _loss("c51")
    q = torch.softmax(torch.randn(rows, K, generator=g), -1)
    r, d = torch.randn(rows, generator=g), torch.zeros(rows, dtype=torch.bool)
    fns: dict[str, Callable[[Tensor], Tensor]] = {
        "value": lambda t: hl.value_from_logits(t),
        "transform_from_probs": lambda t: hl.transform_from_probs(t.softmax(-1)),
        "expected_value": lambda t: F.value_from_logits(t, hl.centers),
        "entropy": F.categorical_entropy,
        "hl_gauss": lambda t: hl(t, y),
        "two_hot": lambda t: th(t, y),
        "c51": lambda t: c51(t, c51.project(q + 0 * t, r, 0.9, d)),
        "cross_entropy_with_probs": lambda t: F.cross_entropy_with_probs(t, q),
    }
    for name, fn in fns.items():
        with torch.no_grad():
            traced = _trace(fn, a)
            torch.testing.assert_close(traced(b), fn(b), msg=name)
        traced = _trace(fn, a.clone().requires_grad_())
        x, x_eager = b.clone().requires_grad_(), b.clone().requires_grad_()
        (gt,) = torch.autograd.grad(traced(x).sum(), x)
        (ge,) = torch.autograd.grad(fn(x_eager).sum(), x_eager)
        torch.testing.assert_close(gt, ge, msg=name)


@backend_independent
def test_the_losses_are_not_scriptable() -> None:
    """``torch.jit.script`` does not apply (the functions take Python objects): tracing does."""
    with pytest.raises(Exception):  # noqa: B017 - TorchScript's error types vary by release
        torch.jit.script(_loss("hl_gauss"))


# --------------------------------------------------------------------------------------------
# no gradient work without a graph; edge values of the pure path
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_no_gradient_buffer_is_computed_without_a_graph(kind: str) -> None:
    if not native.info()["enabled"]:
        pytest.skip("the native kernels compute the gradient in the forward pass")
    rows = 4096
    g = torch.Generator().manual_seed(9)
    loss_fn = _loss(kind)
    second, _ = _target(kind, loss_fn, rows, g)
    logits = torch.randn(rows, K, generator=g, requires_grad=True)
    size = logits.numel() * logits.element_size()
    for context in (torch.no_grad, torch.inference_mode):

        def step(context: Any = context) -> None:
            with context():
                loss_fn(logits, second)

        step()
        assert cpu_peak_bytes(step) < 0.5 * size, context  # the gradient would be 1.0x


@pytest.mark.parametrize("rows", [8, ABOVE_NATIVE, ABOVE_DENSE])
@pytest.mark.parametrize("kind", ["two_hot", "c51", "probs"])
def test_minus_inf_logit_without_target_mass_gives_a_finite_loss(kind: str, rows: int) -> None:
    g = torch.Generator().manual_seed(11)
    logits = torch.randn(rows, K, generator=g)
    logits[:, -10:] = -torch.inf  # bins that no target reaches
    y = 6 * torch.rand(rows, generator=g) - 5  # in [-5, 1]: atoms 0..30
    if kind == "probs":
        p = torch.softmax(torch.randn(rows, K, generator=g), -1)
        p[:, -12:] = 0.0
        p = p / p.sum(-1, keepdim=True)
        loss_fn: Any = lambda t: F.cross_entropy_with_probs(t, p)  # noqa: E731
    elif kind == "c51":
        c51 = _loss("c51")
        q = torch.zeros(rows, K)
        q[:, :20] = 1.0 / 20
        p = c51.project(q, y, 0.5, torch.zeros(rows, dtype=torch.bool))
        loss_fn = lambda t: c51(t, p)  # noqa: E731
    else:
        th = _loss("two_hot")
        p = th.transform_to_probs(y)
        loss_fn = lambda t: th(t, y)  # noqa: E731
    assert (p[:, -11:] == 0).all()
    x = logits.clone().requires_grad_()
    out = loss_fn(x)
    (grad,) = torch.autograd.grad(out, x)
    assert torch.isfinite(out) and torch.isfinite(grad).all()
    _close(out, _ref(logits.double(), p.double(), "mean"))


@pytest.mark.parametrize("kind", ["hl_gauss", "two_hot"])
def test_sum_over_a_million_logits_is_accurate(kind: str) -> None:
    g = torch.Generator().manual_seed(13)
    rows = (1 << 20) // K
    logits, y = torch.randn(rows, K, generator=g), 8 * torch.rand(rows, generator=g) - 4
    loss_fn = _loss(kind, "sum")
    out = loss_fn(logits, y).double()
    expected = loss_fn(logits.double(), y.double())  # the same maths in float64
    assert abs(out / expected - 1) < 3e-7, float(out / expected - 1)


@backend_independent
def test_categorical_entropy_of_a_zero_probability_bin() -> None:
    logits = torch.tensor([[0.0, 0.0, -torch.inf]], requires_grad=True)
    h = F.categorical_entropy(logits)
    (grad,) = torch.autograd.grad(h.sum(), logits)
    torch.testing.assert_close(h, torch.tensor([0.6931472]))
    assert torch.isfinite(grad).all()


def test_native_backward_after_the_graph_was_freed_says_so() -> None:
    if not native.info()["enabled"]:
        pytest.skip("a native Function's behaviour")
    logits = torch.randn(4, K, requires_grad=True)
    loss = _loss("hl_gauss")(logits, torch.randn(4))
    loss.backward()
    with pytest.raises(RuntimeError, match="backward through the graph a second time"):
        loss.backward()
