"""Value transforms: float64 references, round trips to 1e-6 relative in
float32 down to |x| = 1e-6, gradients at 0, and rlax's h^-1 as a regression test."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hlgauss_torch import HTransform, SymlogTransform, h_inverse, h_transform, symexp, symlog
from hlgauss_torch.support import transformed_edges

EPS = 1e-3
MAGS = np.concatenate([np.logspace(-6, 6, 1201), [1.0, 2.0, 3.0]])
X = torch.tensor(np.concatenate([MAGS, -MAGS, [0.0]]), dtype=torch.float32)


def _symlog_ref(x: float) -> float:
    return math.copysign(math.log1p(abs(x)), x)


def _h_ref(x: float, eps: float = EPS) -> float:
    return math.copysign(math.sqrt(abs(x) + 1) - 1, x) + eps * x


def _rel(a: torch.Tensor, b: np.ndarray) -> float:
    b = np.asarray(b, dtype=np.float64)
    a64 = a.double().numpy()
    scale = np.where(b == 0, 1.0, np.abs(b))
    return float(np.max(np.abs(a64 - b) / scale))


def test_symlog_matches_float64_reference() -> None:
    ref = np.array([_symlog_ref(v) for v in X.double().tolist()])
    assert _rel(symlog(X), ref) <= 1e-6


def test_h_matches_float64_reference() -> None:
    # mpmath-free float64 closed form is accurate enough in float64 for |x| >= 1e-6
    ref = np.array([_h_ref(v) for v in X.double().tolist()])
    assert _rel(h_transform(X), ref) <= 1e-6


@pytest.mark.parametrize(("fwd", "inv"), [(symlog, symexp), (h_transform, h_inverse)])
def test_round_trip_float32(fwd, inv) -> None:  # type: ignore[no-untyped-def]
    back = inv(fwd(X))
    assert _rel(back, X.double().numpy()) <= 1e-6
    y = fwd(X)
    assert _rel(fwd(inv(y)), y.double().numpy()) <= 1e-6
    assert (back[X == 0] == 0).all()


@pytest.mark.parametrize(("fwd", "inv"), [(symlog, symexp), (h_transform, h_inverse)])
def test_inverse_matches_float64_inverse(fwd, inv) -> None:  # type: ignore[no-untyped-def]
    # evaluate the inverse at float32 points and compare with the exact inverse there
    y = fwd(X)
    if fwd is symlog:
        ref = [math.copysign(math.expm1(abs(v)), v) for v in y.double().tolist()]
    else:  # solve h(x) = v for x in float64 by the (float64-accurate) rationalised form
        ref = []
        for v in y.double().tolist():
            a = 1 + 2 * EPS
            s = 2 * abs(v) / (math.sqrt(a * a + 4 * EPS * abs(v)) + a)
            ref.append(math.copysign(s * (s + 2), v))
            assert abs(_h_ref(ref[-1]) - v) <= 1e-12 * max(1.0, abs(v)) + 1e-18
    assert _rel(inv(y), np.array(ref)) <= 1e-6


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, width=32), min_size=1, max_size=32))
def test_property_round_trip(xs: list[float]) -> None:
    x = torch.tensor(xs, dtype=torch.float32)
    # the issue asks for |x| >= 1e-6; the rationalised forms keep it down to normal floats
    x = torch.cat([x[(x.abs() >= 1e-30) | (x == 0)], torch.tensor([1e-6, -1e-6])])
    for fwd, inv in [(symlog, symexp), (h_transform, h_inverse)]:
        back = inv(fwd(x))
        assert back.dtype == torch.float32 and back.shape == x.shape
        assert _rel(back, x.double().numpy()) <= 1e-6
        y = fwd(x)
        assert (torch.sign(y) == torch.sign(x)).all()  # odd and sign-preserving


def test_monotone() -> None:
    x = torch.linspace(-50.0, 50.0, 100001, dtype=torch.float64)
    for f in (symlog, symexp, h_transform, h_inverse):
        assert (f(x)[1:] > f(x)[:-1]).all()


# ------------------------------------------------------------------------------------------
# gradients
# ------------------------------------------------------------------------------------------


def test_symlog_gradient_at_zero_is_one() -> None:
    x = torch.zeros(3, requires_grad=True)
    symlog(x).sum().backward()
    assert x.grad.tolist() == [1.0, 1.0, 1.0]
    # (the textbook sign(x) * log1p(|x|) has gradient 0 there)
    x2 = torch.zeros(1, requires_grad=True)
    (torch.sign(x2) * torch.log1p(x2.abs())).backward()
    assert x2.grad.item() == 0.0


def test_gradients_at_zero() -> None:
    for f, expected in [(symexp, 1.0), (h_transform, 0.5 + EPS), (h_inverse, 1 / (0.5 + EPS))]:
        x = torch.zeros(1, dtype=torch.float64, requires_grad=True)
        f(x).backward()
        assert x.grad.item() == pytest.approx(expected, rel=1e-9), f.__name__


@pytest.mark.parametrize("f", [symlog, symexp, h_transform, h_inverse])
def test_gradcheck_float64(f) -> None:  # type: ignore[no-untyped-def]
    x = torch.tensor([-30.0, -2.0, -1e-3, 1e-3, 0.7, 9.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (x,))
    g = torch.autograd.grad(f(x).sum(), x)[0]
    assert torch.isfinite(g).all()


def test_no_nan_gradient_anywhere() -> None:
    x = torch.tensor([-1e30, -1.0, -0.0, 0.0, 1e-30, 1e30], requires_grad=True)
    for f in (symlog, h_transform, h_inverse):
        (g,) = torch.autograd.grad(f(x).sum(), x)
        assert not torch.isnan(g).any(), f.__name__


# ------------------------------------------------------------------------------------------
# regression: rlax.signed_parabolic (h^-1) cancels for small |x|
# ------------------------------------------------------------------------------------------


def rlax_signed_parabolic(x: torch.Tensor, eps: float = EPS) -> torch.Tensor:
    """rlax.signed_parabolic, re-typed: the closed form quoted for h^-1."""
    z = torch.sqrt(1 + 4 * eps * (eps + 1 + torch.abs(x))) / 2 / eps - 1 / 2 / eps
    return torch.sign(x) * (torch.square(z) - 1)


def test_regression_h_inverse_exact_for_tiny_values() -> None:
    x = torch.tensor([1e-6, -1e-6, 1e-5, 3e-6], dtype=torch.float32)
    h = h_transform(x)
    rlax = rlax_signed_parabolic(h)
    assert (rlax / x - 1).abs().max().item() > 10  # about 60x off at 1e-6
    ours = h_inverse(h)
    assert (ours / x - 1).abs().max().item() <= 1e-6


# ------------------------------------------------------------------------------------------
# transform objects and transformed bins
# ------------------------------------------------------------------------------------------


def test_transform_objects() -> None:
    x = torch.linspace(-50, 50, 11)
    torch.testing.assert_close(SymlogTransform().forward(x), symlog(x))
    torch.testing.assert_close(SymlogTransform().inverse(x), symexp(x))
    torch.testing.assert_close(HTransform(0.01).forward(x), h_transform(x, 0.01))
    torch.testing.assert_close(HTransform(0.01).inverse(x), h_inverse(x, 0.01))
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="eps"):
            HTransform(bad)
        with pytest.raises(ValueError, match="eps"):
            h_transform(x, bad)


@pytest.mark.parametrize("t", [SymlogTransform(), HTransform()])
def test_transformed_edges(t) -> None:  # type: ignore[no-untyped-def]
    e = transformed_edges(-100.0, 100.0, 20, t)
    assert e.shape == (21,) and e[0] == -100.0 and e[-1] == 100.0
    assert (e[1:] > e[:-1]).all()
    w = e[1:] - e[:-1]
    assert w[10] < w[0] / 5  # dense near 0, sparse for large magnitudes
    # uniform in the transformed space
    te = t.forward(e.double())
    torch.testing.assert_close(
        te[1:] - te[:-1],
        torch.full((20,), float(te[1] - te[0]), dtype=torch.float64),
        rtol=1e-5,
        atol=1e-6,
    )


@pytest.mark.parametrize("fn", [h_transform, h_inverse, symlog, symexp])
def test_infinities_map_to_infinities_of_the_same_sign(fn) -> None:  # type: ignore[no-untyped-def]
    for dtype in (torch.float32, torch.float64):
        x = torch.tensor([math.inf, -math.inf, 1.0, -1.0], dtype=dtype, requires_grad=True)
        y = fn(x)
        assert y[0] == math.inf and y[1] == -math.inf, (fn.__name__, y)
        y.sum().backward()
        assert not torch.isnan(x.grad).any(), (fn.__name__, x.grad)  # type: ignore[union-attr]


@pytest.mark.parametrize("fn", [h_transform, h_inverse, HTransform])
@pytest.mark.parametrize("eps", [math.nan, math.inf, -math.inf, 0.0, -1e-3])
def test_h_refuses_an_eps_that_is_not_a_finite_positive_number(fn, eps: float) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="eps must be a finite number > 0"):
        fn(torch.ones(2), eps=eps) if fn is not HTransform else HTransform(eps=eps)


@pytest.mark.parametrize("fn", [symlog, symexp])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_symlog_and_symexp_are_exact_for_subnormals(fn, dtype: torch.dtype) -> None:  # type: ignore[no-untyped-def]
    tiny = torch.finfo(dtype).tiny
    smallest = float(torch.nextafter(torch.zeros((), dtype=dtype), torch.ones((), dtype=dtype)))
    mags = torch.tensor([smallest, 2 * smallest, 7 * smallest, tiny / 3, tiny / 2], dtype=dtype)
    x = torch.cat([mags, -mags])
    assert bool((x != 0).all())
    y = fn(x)
    assert torch.equal(y, x), (fn.__name__, dtype, y, x)  # f(x) = x to rounding there
    # and on a tensor long enough for the vectorised kernels
    long = x.repeat(64)
    assert torch.equal(fn(long), long)
