"""Attributes assigned after construction: derived state follows them, bad values are refused.

A loss whose ``sigma`` is assigned computes what a loss built with that ``sigma`` computes, on
the native kernels and on the pure-PyTorch path, in float32 and float64.
"""

from __future__ import annotations

import pytest
import torch
from _helpers import backend_independent

from hlgauss_torch import HLGaussLoss, TwoHotLoss

pytestmark = pytest.mark.usefixtures("loss_backend")  # native and pure-PyTorch paths


def _loss_and_grad(loss_fn: HLGaussLoss, logits: torch.Tensor, y: torch.Tensor) -> tuple:
    x = logits.clone().requires_grad_(True)
    loss = loss_fn(x, y)
    (grad,) = torch.autograd.grad(loss, x)
    return loss.detach(), grad


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("rows", [64, 2000])
@pytest.mark.parametrize("out_of_range", ["clip", "truncate"])
def test_assigned_sigma_gives_the_loss_of_a_loss_built_with_it(
    dtype: torch.dtype, rows: int, out_of_range: str
) -> None:
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(rows, 101, generator=gen, dtype=dtype)
    y = torch.rand(rows, generator=gen, dtype=dtype) * 2.4 - 1.2
    width = 2.0 / 101
    assigned = HLGaussLoss(-1.0, 1.0, 101, out_of_range=out_of_range)
    assigned.sigma = 5 * width  # the window must grow from 11 bins to 61
    fresh = HLGaussLoss(-1.0, 1.0, 101, sigma=5 * width, out_of_range=out_of_range)
    loss_a, grad_a = _loss_and_grad(assigned, logits, y)
    loss_f, grad_f = _loss_and_grad(fresh, logits, y)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(loss_a, loss_f, rtol=tol, atol=tol)
    torch.testing.assert_close(grad_a, grad_f, rtol=tol, atol=tol)
    torch.testing.assert_close(
        assigned.transform_to_probs(y), fresh.transform_to_probs(y), rtol=tol, atol=tol
    )
    assert assigned.sigma_ratio == pytest.approx(5.0)


def test_assigned_narrower_sigma_gives_the_loss_of_a_loss_built_with_it() -> None:
    logits = torch.randn(300, 51, generator=torch.Generator().manual_seed(1))
    y = torch.linspace(-12.0, 12.0, 300)
    assigned = HLGaussLoss(-10.0, 10.0, 51, sigma=3.0)
    assigned.sigma = 0.1
    fresh = HLGaussLoss(-10.0, 10.0, 51, sigma=0.1)
    for a, f in zip(_loss_and_grad(assigned, logits, y), _loss_and_grad(fresh, logits, y)):
        torch.testing.assert_close(a, f, rtol=1e-6, atol=1e-6)


@backend_independent
@pytest.mark.parametrize("sigma", [-0.5, 0.0, float("nan"), float("inf"), 1e-45])
def test_assigning_a_bad_sigma_raises_and_keeps_the_old_one(sigma: float) -> None:
    loss_fn = HLGaussLoss(-1.0, 1.0, 21)
    before = loss_fn.sigma
    with pytest.raises(ValueError, match="sigma"):
        loss_fn.sigma = sigma
    assert loss_fn.sigma == before


@backend_independent
def test_assigning_a_sigma_of_another_type_raises() -> None:
    loss_fn = HLGaussLoss(-1.0, 1.0, 21)
    with pytest.raises(TypeError, match="sigma must be a real number"):
        loss_fn.sigma = "0.1"  # type: ignore[assignment]


@backend_independent
@pytest.mark.parametrize(
    ("make", "name", "value"),
    [
        (lambda: HLGaussLoss(-1.0, 1.0, 21), "out_of_range", "wrap"),
        (lambda: HLGaussLoss(-1.0, 1.0, 21), "nan_policy", "skip"),
        (lambda: TwoHotLoss(-1.0, 1.0, 21), "nan_policy", "zero"),
        (lambda: HLGaussLoss(-1.0, 1.0, 21), "reduction", "avg"),
        (lambda: TwoHotLoss(-1.0, 1.0, 21), "reduction", "avg"),
    ],
)
def test_assigning_an_unknown_choice_raises_naming_the_attribute(make, name, value) -> None:  # type: ignore[no-untyped-def]
    loss_fn = make()
    before = getattr(loss_fn, name)
    with pytest.raises(ValueError, match=f"{name} must be one of"):
        setattr(loss_fn, name, value)
    assert getattr(loss_fn, name) == before


def test_assigned_out_of_range_takes_effect() -> None:
    logits = torch.randn(8, 21, generator=torch.Generator().manual_seed(2))
    y = torch.full((8,), 5.0)  # far outside [-1, 1]: clip and truncate differ
    assigned = HLGaussLoss(-1.0, 1.0, 21)
    assigned.out_of_range = "truncate"
    fresh = HLGaussLoss(-1.0, 1.0, 21, out_of_range="truncate")
    torch.testing.assert_close(assigned(logits, y), fresh(logits, y))
    assert not torch.allclose(HLGaussLoss(-1.0, 1.0, 21)(logits, y), fresh(logits, y))
