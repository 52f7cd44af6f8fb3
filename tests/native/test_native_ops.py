"""Each native kernel against an independent float64 reference: the fused cross-entropy, the
in-row HL-Gauss and Two-Hot targets, the C51 projection, the expected value, their gradients
(gradcheck) and extreme logits.

The loss-level tests (test_hl_gauss, test_two_hot, test_c51, test_fast_paths,
test_module_behaviour) run once per backend; these test the kernels themselves."""

from __future__ import annotations

import math

import pytest
import torch
from _native_reference import (
    EDGE_SETS,
    make_inputs,
    ref_cross_entropy,
    ref_expected_value,
    ref_row_losses,
    requires_kernels,
    row_target_ce,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import Tensor

from hlgauss_torch import HLGaussLoss, _backend, _targets
from hlgauss_torch import functional as F
from hlgauss_torch._validation import window_size
from hlgauss_torch.native import _abi, _loader
from hlgauss_torch.native import _ops as kernels

pytestmark = requires_kernels


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 40),
    num_bins=st.sampled_from([2, 3, 7, 15, 16, 17, 31, 32, 33, 51, 64, 101, 128, 257]),
    window=st.integers(1, 24),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    per_row=st.booleans(),
    scale=st.sampled_from([0.0, 1.0, 30.0, 1e3]),
    seed=st.integers(0, 2**16),
)
def test_cross_entropy_kernel_matches_float64_reference(
    n: int,
    num_bins: int,
    window: int,
    dtype: torch.dtype,
    per_row: bool,
    scale: float,
    seed: int,
) -> None:
    k = min(window, num_bins)
    logits, start, nw = make_inputs(n, num_bins, k, dtype, seed, scale)
    x = logits.clone().requires_grad_()
    out = kernels.cross_entropy(x, start, nw, per_row)
    assert out.dtype == dtype
    assert out.shape == ((n,) if per_row else ())
    gout = torch.randn(out.shape, dtype=dtype)
    (grad,) = torch.autograd.grad(out, x, gout)
    x64 = logits.double().requires_grad_()
    ref = ref_cross_entropy(x64, start, nw, per_row)
    (ref_grad,) = torch.autograd.grad(ref, x64, gout.double())
    # float32: ~1e-6 relative in the log-probabilities, whose size grows with the logits' scale
    tol = 1e-12 if dtype == torch.float64 else 4e-6
    atol = tol * (1.0 + scale) * (n if not per_row else 1)
    torch.testing.assert_close(out.double(), ref, rtol=tol, atol=atol)
    torch.testing.assert_close(grad.double(), ref_grad, rtol=tol, atol=tol * (1.0 + scale))


@pytest.mark.parametrize("per_row", [False, True])
@pytest.mark.parametrize(("num_bins", "k"), [(7, 7), (21, 5), (40, 40), (33, 2)])
def test_cross_entropy_kernel_passes_gradcheck(num_bins: int, k: int, per_row: bool) -> None:
    logits, start, nw = make_inputs(6, num_bins, k, torch.float64, seed=num_bins + k)
    x = logits.requires_grad_()
    assert torch.autograd.gradcheck(lambda t: kernels.cross_entropy(t, start, nw, per_row), (x,))


def test_float32_exp_is_accurate_over_the_whole_range() -> None:
    # The float32 kernel's own exp: softmax of rows spanning [-87, 0] after the shift, and of
    # rows whose entries differ by less than one ulp of their size.
    logits = torch.stack(
        [torch.linspace(-87.0, 0.0, 101), torch.full((101,), 1e4) + torch.arange(101) * 1e-3]
    )
    nw = -torch.full((2, 101), 1.0 / 101)
    x = logits.clone().requires_grad_()
    out = kernels.cross_entropy(x, None, nw, True)
    (grad,) = torch.autograd.grad(out.sum(), x)
    x64 = logits.double().requires_grad_()
    ref = ref_cross_entropy(x64, None, nw, True)
    (ref_grad,) = torch.autograd.grad(ref.sum(), x64)
    torch.testing.assert_close(out.double(), ref, rtol=2e-7, atol=1e-5)
    torch.testing.assert_close(grad.double(), ref_grad, rtol=0, atol=2e-7)


def test_extreme_logits_behave_like_log_softmax() -> None:
    inf, nan = float("inf"), float("nan")
    logits = torch.tensor(
        [
            [0.0, -inf, 1.0, 2.0],  # -inf outside the window: finite loss, zero gradient there
            [nan, 0.0, 0.0, 0.0],  # NaN anywhere: NaN, as torch.log_softmax gives
            [0.0, 0.0, inf, 0.0],  # +inf: NaN, as torch.log_softmax gives
            [-inf, -inf, -inf, -inf],  # nothing finite: NaN
            [1e30, -1e30, 0.0, 5.0],  # huge finite values stay finite
        ]
    )
    start = torch.tensor([2, 0, 0, 0, 0])
    nw = torch.full((5, 2), -0.5)
    x = logits.clone().requires_grad_()
    out = kernels.cross_entropy(x, start, nw, True)
    (grad,) = torch.autograd.grad(out.sum(), x)
    ref = ref_cross_entropy(logits, start, nw, True)
    torch.testing.assert_close(out.double(), ref, equal_nan=True)
    assert torch.isfinite(out[[0, 4]]).all()
    assert grad[0, 1] == 0.0
    assert torch.isfinite(grad[[0, 4]]).all()
    assert torch.isnan(out[1:4]).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("factors", ["scale", "rows", "per_row"])
def test_probability_targets_are_scaled_in_the_kernel(dtype: torch.dtype, factors: str) -> None:
    """Dense probabilities with the reduction's row factors applied in C (no scaled copy)."""
    g = torch.Generator().manual_seed(12)
    n, k = 37, 51
    logits = (3 * torch.randn(n, k, generator=g)).to(dtype)
    p = torch.softmax(2 * torch.randn(n, k, generator=g), -1).to(dtype)
    r = torch.rand(n, generator=g).to(dtype)
    rows, scale, per_row = {
        "scale": (None, 0.25, False),
        "rows": (r, 1.0, False),
        "per_row": (None, 1.0, True),
    }[factors]
    factor = r if factors == "rows" else torch.full((n,), scale, dtype=dtype)
    x = logits.clone().requires_grad_()
    out = kernels.probs_cross_entropy(x, p, rows, scale, per_row)
    (grad,) = torch.autograd.grad(out.sum(), x)
    ref_rows, ref_grad = ref_row_losses(logits, factor.unsqueeze(-1) * p)  # r_n CE_n per row
    ref = ref_rows if per_row else ref_rows.sum()
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    torch.testing.assert_close(out.double(), ref, rtol=tol, atol=tol)
    torch.testing.assert_close(grad.double(), ref_grad, rtol=tol, atol=tol)
    if dtype == torch.float64:
        x64 = logits.clone().requires_grad_()
        assert torch.autograd.gradcheck(
            lambda t: kernels.probs_cross_entropy(t, p, rows, scale, per_row), (x64,)
        )


@pytest.mark.parametrize("name", sorted(EDGE_SETS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_hl_gauss_target_kernels_match_the_torch_path(name: str, dtype: torch.dtype) -> None:
    edges, is_uniform = EDGE_SETS[name]
    edges = edges.to(dtype)
    k = edges.numel() - 1
    uniform = (float(edges[0]), float(edges[1] - edges[0])) if is_uniform else None
    # on edges, between them, at both ends, beyond them, far beyond, and NaN
    y = torch.cat([edges, (edges[1:] + edges[:-1]) / 2, torch.tensor([-1e30, 1e30, 7.0, -9.0])])
    y = torch.cat([y, torch.tensor([float("nan")])]).to(dtype)
    sigma = 0.3 if is_uniform else 0.02  # both give windows narrower than the support
    window = window_size(sigma, float((edges[1:] - edges[:-1]).min()), k, dtype)
    assert window < k
    _, p = _targets.hl_gauss_window_fast(y.double(), edges.double(), sigma, k, uniform)  # all bins
    # the window reaches 6 sigma in float32 and 9 sigma in float64: below either's resolution
    tol = 1e-12 if dtype == torch.float64 else 3e-7
    # the whole loss with the target built in the kernel's rows: per-row values and gradient
    g = torch.Generator().manual_seed(3)
    logits = (3 * torch.randn(y.numel(), k, generator=g)).to(dtype)
    rows, grad, nans = row_target_ce(
        "hl_gauss", logits, y, edges, uniform, sigma=sigma, window=window
    )
    assert nans == 1
    ref_rows, ref_grad = ref_row_losses(logits[:-1], p[:-1])
    torch.testing.assert_close(rows[:-1].double(), ref_rows, rtol=0, atol=30 * tol)
    torch.testing.assert_close(grad[:-1].double(), ref_grad, rtol=0, atol=tol)
    assert math.isnan(rows[-1].item()) and torch.isnan(grad[-1]).all()
    # row factors r_n scale each row's value and gradient (a weighted or masked reduction)
    r = torch.rand(y.numel() - 1, generator=g).to(dtype)
    total, grad_r, _ = row_target_ce(
        "hl_gauss", logits[:-1], y[:-1], edges, uniform, r, False, sigma=sigma, window=window
    )
    torch.testing.assert_close(total.double(), (r.double() * ref_rows).sum(), rtol=1e-6, atol=0)
    torch.testing.assert_close(
        grad_r.double(), r.double().unsqueeze(-1) * ref_grad, rtol=0, atol=tol
    )
    p = p.to(dtype)
    # the window form: the same masses, found from the standardised edges
    x = torch.empty(y.numel(), window + 1, dtype=dtype)
    start = torch.empty(y.numel(), dtype=torch.int64)
    edges_kernel = _loader.KERNELS[dtype]["gauss_edges"]
    lo, width = uniform or (0.0, 1.0)
    nans = edges_kernel(
        y.data_ptr(), y.numel(), edges.contiguous().data_ptr(), k, window,
        _targets.INV_SQRT2 / sigma, int(uniform is not None), lo, 1.0 / width,
        start.data_ptr(), x.data_ptr(), 1,
    )  # fmt: skip
    assert nans == 1
    assert int(start.min()) >= 0 and int(start.max()) <= k - window
    e = torch.special.erf(x[:-1])
    p_win = torch.diff(e, dim=-1) / (e[:, -1:] - e[:, :1])
    dense = torch.zeros(y.numel() - 1, k, dtype=dtype)
    dense.scatter_(1, start[:-1, None] + torch.arange(window), p_win)
    torch.testing.assert_close(dense, p[:-1], rtol=0, atol=tol)


def test_vector_erf_is_as_accurate_as_pytorchs() -> None:
    """The kernels' float32 erf against float64 over [-6, 6], ends, zeros, inf and NaN."""
    lib = _loader.library()
    lib.hlg_erf_f32.restype, lib.hlg_erf_f32.argtypes = None, [_abi.P, _abi.I64, _abi.P]
    grid = torch.linspace(-6.0, 6.0, 1_200_001, dtype=torch.float64)
    special = torch.tensor([0.0, -0.0, 1e-30, -1e-30, 1e-45, 0.875, -0.875, 3.92, 4.0, -4.0])
    x = torch.cat([grid.float(), special, torch.tensor([math.inf, -math.inf, math.nan])])
    out = torch.empty_like(x)
    lib.hlg_erf_f32(x.data_ptr(), x.numel(), out.data_ptr())
    n = x.numel() - 3
    ref = torch.special.erf(x[:n].double())
    err = (out[:n].double() - ref).abs().max().item()
    torch_err = (torch.special.erf(x[:n]).double() - ref).abs().max().item()
    assert err < 1e-7, (err, torch_err)  # 5.8e-8 with FMA (AVX2, AVX-512), 8.7e-8 without
    assert out[-3].item() == 1.0 and out[-2].item() == -1.0 and math.isnan(out[-1].item())
    assert (out[:n].abs() <= 1).all() and torch.equal(out[:n].sign(), x[:n].sign())


@pytest.mark.parametrize("name", sorted(EDGE_SETS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_two_hot_target_kernel_matches_two_hot_probs(name: str, dtype: torch.dtype) -> None:
    z, is_uniform = EDGE_SETS[name]
    z = z.to(dtype)
    uniform = (float(z[0]), float(z[1] - z[0])) if is_uniform else None
    y = torch.cat([z, (z[1:] + z[:-1]) / 2, torch.tensor([-1e30, 1e30, 7.0, -9.0, 0.05])])
    y = torch.cat([y, torch.tensor([float("nan")])]).to(dtype)
    expected = F.two_hot_probs(y[:-1].double(), z.double())
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    g = torch.Generator().manual_seed(4)
    logits = (3 * torch.randn(y.numel(), z.numel(), generator=g)).to(dtype)
    rows, grad, nans = row_target_ce("two_hot", logits, y, z, uniform)
    assert nans == 1
    ref_rows, ref_grad = ref_row_losses(logits[:-1], expected)
    torch.testing.assert_close(rows[:-1].double(), ref_rows, rtol=0, atol=30 * tol)
    torch.testing.assert_close(grad[:-1].double(), ref_grad, rtol=0, atol=tol)
    assert math.isnan(rows[-1].item()) and torch.isnan(grad[-1]).any()
    # the gradient is softmax - p: its two-hot part is exactly the pair around each target
    p_from_grad = torch.softmax(logits[:-1].double(), -1) - grad[:-1].double()
    torch.testing.assert_close(p_from_grad, expected, rtol=0, atol=10 * tol)


@pytest.mark.parametrize("kind", ["hl_gauss", "two_hot"])
@pytest.mark.parametrize("per_row", [False, True])
def test_row_target_kernel_passes_gradcheck(kind: str, per_row: bool) -> None:
    g = torch.Generator().manual_seed(13)
    n, k = 9, 21
    x = torch.randn(n, k, generator=g, dtype=torch.float64, requires_grad=True)
    y = 6 * torch.rand(n, generator=g, dtype=torch.float64) - 3  # some beyond [-2, 2]
    support = torch.linspace(-2.0, 2.0, k + 1 if kind == "hl_gauss" else k, dtype=torch.float64)
    spacing = float(support[1] - support[0])
    rows = None if per_row else torch.rand(n, generator=g, dtype=torch.float64)

    def f(t: Tensor) -> Tensor:
        out, _ = kernels.row_target_cross_entropy(
            t, y, kind, support, (-2.0, spacing), rows, 1.0, per_row, sigma=0.3, window=9
        )
        return out

    assert torch.autograd.gradcheck(f, (x,))


def test_row_target_kernel_refuses_windows_above_its_limit() -> None:
    edges = torch.linspace(-1.0, 1.0, 302)
    logits, y = torch.zeros(3, 301), torch.zeros(3)
    with pytest.raises(ValueError, match="MAX_ROW_WINDOW"):
        kernels.row_target_cross_entropy(
            logits, y, "hl_gauss", edges, None, None, 1.0, False, sigma=0.5, window=301
        )
    # the loss itself takes the window-edges path for such windows, with the same result
    wide = HLGaussLoss(edges=edges, sigma=0.5)
    assert window_size(wide.sigma, wide.support.min_width, wide.num_bins) > _abi.MAX_ROW_WINDOW
    out = wide(logits, y)
    with _backend.force(native=False):
        ref = wide(logits, y)
    torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_c51_projection_matches_the_torch_path(dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(5)
    n, k = 300, 51
    z = torch.linspace(-10.0, 10.0, k, dtype=dtype)
    q = torch.softmax(3 * torch.randn(n, k, generator=g, dtype=dtype), -1)
    r = 8 * torch.randn(n, generator=g, dtype=dtype)
    r[:5] = torch.tensor([1e30, -1e30, 10.0, -10.0, 0.0], dtype=dtype)  # ends, on an atom
    dones = torch.rand(n, generator=g) < 0.2
    gammas = torch.rand(n, generator=g, dtype=dtype) * 1.2
    gammas[5:10] = -0.5  # Tz decreasing along the atoms: the bracket search restarts
    for discounts in (0.99, gammas):
        out = F.categorical_projection(q, r, discounts, dones, z)
        with _backend.force(native=False):
            ref = F.categorical_projection(q, r, discounts, dones, z)
        tol = 1e-12 if dtype == torch.float64 else 2e-6
        torch.testing.assert_close(out, ref, rtol=0, atol=tol)
        torch.testing.assert_close(out.sum(-1), torch.ones(n, dtype=dtype), rtol=0, atol=tol)
    r_nan = r.clone()
    r_nan[0] = float("nan")
    out = F.categorical_projection(q, r_nan, 0.99, dones, z)
    assert torch.isnan(out[0]).any() and torch.isfinite(out[1:]).all()


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(0, 40),
    num_bins=st.integers(2, 140),
    scale=st.sampled_from([0.1, 3.0, 30.0]),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**16),
)
def test_expected_value_kernel_matches_float64(
    n: int, num_bins: int, scale: float, dtype: torch.dtype, seed: int
) -> None:
    # every row length: shorter than a vector, whole vectors, and a partial last vector
    g = torch.Generator().manual_seed(seed)
    logits = (scale * torch.randn(n, num_bins, generator=g)).to(dtype)
    centers = torch.linspace(-50.0, 150.0, num_bins, dtype=dtype)
    got = kernels.softmax_expectation(logits, centers)
    assert got.shape == (n,) and got.dtype == dtype
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    torch.testing.assert_close(
        got.double(), ref_expected_value(logits, centers), rtol=0, atol=tol * 150
    )


def test_expected_value_extreme_logits_behave_like_softmax() -> None:
    inf, nan = float("inf"), float("nan")
    rows = [
        [0.0, inf, 1.0],  # inf - inf: NaN, as softmax
        [nan, 0.0, 0.0],
        [-inf, 0.0, 0.0],  # weight 0
        [-inf, -inf, -inf],  # NaN, as softmax
        [1e30, -1e30, 0.0],
        [88.0, 87.0, -200.0],
    ]
    for num_bins in (3, 17):  # scalar rows and vector rows
        logits = torch.tensor(rows).repeat(1, (num_bins + 2) // 3)[:, :num_bins].contiguous()
        centers = torch.linspace(1.0, 3.0, num_bins)
        got, ref = kernels.softmax_expectation(logits, centers), ref_expected_value(logits, centers)
        assert torch.equal(got.isnan(), ref.isnan())
        torch.testing.assert_close(got[~got.isnan()].double(), ref[~ref.isnan()], atol=1e-6, rtol=0)
