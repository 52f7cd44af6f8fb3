"""HL-Gauss: target probabilities, loss, gradient, NaN policy and readout, each against an
independent float64 / mpmath reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _helpers import backend_independent
from _reference import cross_entropy_ref, hl_gauss_ref, softmax_ref
from hypothesis import given, settings
from hypothesis import strategies as st

from hlgauss_torch import HLGaussLoss, _backend, padded_range
from hlgauss_torch import functional as F

pytestmark = pytest.mark.usefixtures("loss_backend")  # native and pure-PyTorch paths

SUPPORTS = [(-10.0, 10.0, 51), (0.0, 100.0, 101), (-1.0, 1.0, 2), (0.0, 1.0, 3), (-3.0, 7.0, 600)]
FAR = [6.0, 9.0, 1e4]


def _probs(loss: HLGaussLoss, y: float) -> np.ndarray:
    return loss.transform_to_probs(torch.tensor([y], dtype=torch.float32))[0].double().numpy()


# ------------------------------------------------------------------------------------------
# the target distribution
# ------------------------------------------------------------------------------------------


@backend_independent
@pytest.mark.parametrize(("lo", "hi", "k"), SUPPORTS)
def test_probs_match_reference_inside_support(lo: float, hi: float, k: int) -> None:
    loss = HLGaussLoss(lo, hi, k)
    edges = loss.edges.double().tolist()
    ys = np.linspace(lo, hi, 41, dtype=np.float32).tolist()
    for y in ys:
        p = _probs(loss, y)
        ref = hl_gauss_ref(y, edges, loss.sigma)
        assert np.all(p >= 0)
        np.testing.assert_allclose(p, ref, rtol=0, atol=2e-6)
        assert abs(p.sum() - 1.0) <= 1e-6


@backend_independent
@pytest.mark.parametrize(("lo", "hi", "k"), SUPPORTS)
def test_probs_for_targets_on_every_edge(lo: float, hi: float, k: int) -> None:
    loss = HLGaussLoss(lo, hi, k)
    edges = loss.edges
    on_edges = torch.cat([edges[:: max(1, k // 40)], edges[-1:]])  # every edge up to 40 bins
    p = loss.transform_to_probs(on_edges).double().numpy()
    for y, row in zip(on_edges.double().tolist(), p):
        np.testing.assert_allclose(row, hl_gauss_ref(y, edges.tolist(), loss.sigma), atol=2e-6)
        assert abs(row.sum() - 1.0) <= 1e-6


def _extreme_targets(lo: float, hi: float, sigma: float) -> list[float]:
    out = []
    for n in FAR:
        out += [lo - n * sigma, hi + n * sigma]
    return [*out, 1e30, -1e30, math.inf, -math.inf, 3.4e38, -3.4e38]


@backend_independent
@pytest.mark.parametrize("out_of_range", ["clip", "truncate"])
@pytest.mark.parametrize(("lo", "hi", "k"), SUPPORTS)
def test_probs_far_outside_are_a_distribution(
    lo: float, hi: float, k: int, out_of_range: str
) -> None:
    loss = HLGaussLoss(lo, hi, k, out_of_range=out_of_range)
    ys = _extreme_targets(lo, hi, loss.sigma)
    p = loss.transform_to_probs(torch.tensor(ys, dtype=torch.float32))
    assert p.dtype == torch.float32
    assert torch.isfinite(p).all()
    assert (p >= 0).all()
    assert (p.sum(-1) - 1).abs().max().item() <= 1e-6
    edges = loss.edges.double().tolist()
    for y, row in zip(ys, p.double().numpy()):
        y32 = float(np.float32(y))
        ref = hl_gauss_ref(y32, edges, loss.sigma, out_of_range)
        np.testing.assert_allclose(row, ref, atol=2e-6, err_msg=f"y={y}")


@backend_independent
def test_clip_policy_is_the_distribution_of_the_end_value() -> None:
    loss = HLGaussLoss(-10.0, 10.0, 51)
    far = loss.transform_to_probs(torch.tensor([11.0, 1e30, math.inf, -11.0, -math.inf]))
    ends = loss.transform_to_probs(torch.tensor([10.0, 10.0, 10.0, -10.0, -10.0]))
    torch.testing.assert_close(far, ends, rtol=0, atol=0)
    # the end bin holds P(0 < Z < 1/0.75) / P(Z > 0) = 2 Phi(4/3) - 1 of the mass
    assert float(ends[0, -1]) == pytest.approx(math.erf(4 / 3 / math.sqrt(2)), abs=1e-6)


@backend_independent
def test_truncate_policy_tends_to_one_hot() -> None:
    loss = HLGaussLoss(-10.0, 10.0, 51, out_of_range="truncate")
    p = loss.transform_to_probs(torch.tensor([10.0 + 50 * loss.sigma, 1e30, math.inf, -1e30]))
    assert p[:3, -1].tolist() == [1.0, 1.0, 1.0]
    assert p[3, 0].item() == 1.0


@settings(max_examples=50, deadline=None)
@given(
    lo=st.floats(-1e3, 1e3),
    width=st.floats(1e-2, 1e3),
    k=st.integers(2, 200),
    ratio=st.floats(0.1, 3.0),
    ys=st.lists(st.floats(width=32, allow_nan=False), min_size=1, max_size=8),
    out_of_range=st.sampled_from(["clip", "truncate"]),
)
def test_property_probs_always_a_distribution(
    lo: float, width: float, k: int, ratio: float, ys: list[float], out_of_range: str
) -> None:
    e32 = torch.linspace(lo, lo + width, k + 1, dtype=torch.float64).float()
    if not bool((e32[1:] > e32[:-1]).all()):  # edges not distinct in float32
        with pytest.raises(ValueError, match="too narrow"):
            HLGaussLoss(lo, lo + width, k)
        return
    loss = HLGaussLoss(lo, lo + width, k, sigma_ratio=ratio, out_of_range=out_of_range)
    t = torch.tensor(ys, dtype=torch.float32)
    p = loss.transform_to_probs(t)
    assert p.shape == (len(ys), k)
    assert torch.isfinite(p).all() and (p >= 0).all()
    assert (p.sum(-1).double() - 1).abs().max().item() <= 1e-6
    # the loss path (a window of bins) agrees with the dense probabilities
    logits = torch.randn(len(ys), k)
    ce = HLGaussLoss(
        lo, lo + width, k, sigma_ratio=ratio, out_of_range=out_of_range, reduction="none"
    )(logits, t)
    ref = cross_entropy_ref(logits.numpy(), p.double().numpy())
    assert torch.isfinite(ce).all()
    np.testing.assert_allclose(ce.double().numpy(), ref, rtol=1e-5, atol=1e-5)


@backend_independent
@settings(max_examples=50, deadline=None)
@given(
    dtype=st.sampled_from([torch.float16, torch.bfloat16, torch.float32, torch.float64]),
    shape=st.lists(st.integers(1, 3), min_size=0, max_size=3),
)
def test_property_probs_shape_and_dtype(dtype: torch.dtype, shape: list[int]) -> None:
    loss = HLGaussLoss(-5.0, 5.0, 11)
    t = (torch.randn(shape) * 6).to(dtype)
    p = loss.transform_to_probs(t)
    assert p.shape == (*shape, 11)
    assert p.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    assert torch.allclose(p.sum(-1).double(), torch.ones(shape, dtype=torch.float64), atol=1e-6)


def test_custom_edges_match_reference() -> None:
    # non-uniform edges without a transform: the Gaussian lives on the piecewise-linear map
    # through the edges (bin i is [i, i + 1]), sigma in bins
    edges = [-3.0, -1.0, -0.5, 0.0, 0.1, 0.2, 1.0, 4.0]
    loss = HLGaussLoss(edges=edges, sigma=0.3)
    assert loss.num_bins == 7
    torch.testing.assert_close(
        loss.centers, torch.tensor(edges[:-1]) / 2 + torch.tensor(edges[1:]) / 2
    )
    e = np.asarray(edges)
    grid = np.arange(len(edges), dtype=np.float64)
    for y in [-5.0, -3.0, -0.7, 0.0, 0.15, 2.5, 4.0, 100.0]:
        i = int(np.clip(np.searchsorted(e, y, side="right") - 1, 0, len(edges) - 2))
        u = i + (y - e[i]) / (e[i + 1] - e[i])
        np.testing.assert_allclose(_probs(loss, y), hl_gauss_ref(u, grid, 0.3), atol=2e-6)
        logits = torch.randn(1, 7)
        got = loss(logits, torch.tensor([y]))
        ref = cross_entropy_ref(logits.numpy(), hl_gauss_ref(u, grid, 0.3)[None])
        assert abs(got.item() - ref[0]) < 1e-5


@backend_independent
def test_default_sigma_is_three_quarters_of_a_bin() -> None:
    loss = HLGaussLoss(-10.0, 10.0, 51)
    assert loss.sigma == pytest.approx(0.75 * 20 / 51)
    assert loss.sigma_ratio == pytest.approx(0.75)
    assert HLGaussLoss(0.0, 1.0, 10, sigma=0.2).sigma == 0.2
    assert HLGaussLoss(0.0, 1.0, 10, sigma_ratio=2.0).sigma == pytest.approx(0.2)
    # uniform edges are linspace(min, max, K + 1), the paper's listing
    torch.testing.assert_close(loss.edges, torch.linspace(-10.0, 10.0, 52))


# ------------------------------------------------------------------------------------------
# the loss and its gradient
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(7,), (3, 5), (2, 3, 4), ()])
def test_loss_matches_reference(shape: tuple[int, ...]) -> None:
    torch.manual_seed(0)
    loss_fn = HLGaussLoss(-4.0, 4.0, 33, reduction="none")
    logits = torch.randn(*shape, 33) * 3
    target = torch.randn(shape) * 5  # some inside, some outside
    got = loss_fn(logits, target)
    assert got.shape == shape
    edges = loss_fn.edges.tolist()
    p = np.stack([hl_gauss_ref(y, edges, loss_fn.sigma) for y in target.reshape(-1).tolist()])
    ref = cross_entropy_ref(logits.reshape(-1, 33).numpy(), p).reshape(shape)
    np.testing.assert_allclose(got.double().numpy(), ref, rtol=2e-6, atol=2e-5)


def test_logit_gradient_is_softmax_minus_p() -> None:
    torch.manual_seed(1)
    loss_fn = HLGaussLoss(-4.0, 4.0, 33, reduction="sum")
    logits = (torch.randn(6, 4, 33) * 2).requires_grad_()
    target = torch.randn(6, 4) * 3
    loss_fn(logits, target).backward()
    edges = loss_fn.edges.tolist()
    p = np.stack([hl_gauss_ref(y, edges, loss_fn.sigma) for y in target.reshape(-1).tolist()])
    ref = softmax_ref(logits.detach().reshape(-1, 33).numpy()) - p
    np.testing.assert_allclose(logits.grad.reshape(-1, 33).double().numpy(), ref, atol=2e-6)
    # "mean" divides the same gradient by the number of elements
    logits.grad = None
    HLGaussLoss(-4.0, 4.0, 33)(logits, target).backward()
    np.testing.assert_allclose(logits.grad.reshape(-1, 33).double().numpy(), ref / 24, atol=1e-7)


@pytest.mark.parametrize("out_of_range", ["clip", "truncate"])
def test_gradcheck_float64(out_of_range: str) -> None:
    loss_fn = HLGaussLoss(-2.0, 2.0, 9, out_of_range=out_of_range, reduction="none")
    logits = torch.randn(3, 2, 9, dtype=torch.float64, requires_grad=True)
    target = torch.tensor([[-3.0, -1.0], [0.1, 0.9], [2.0, 7.0]], dtype=torch.float64)
    w = torch.rand(3, 2, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: loss_fn(x, target, weight=w), (logits,))
    assert torch.autograd.gradcheck(lambda x: HLGaussLoss(-2.0, 2.0, 9)(x, target), (logits,))


def test_target_gets_no_gradient() -> None:
    loss_fn = HLGaussLoss(-2.0, 2.0, 9)
    logits = torch.randn(4, 9, requires_grad=True)
    target = torch.randn(4, requires_grad=True)
    loss = loss_fn(logits, target)
    (g_target,) = torch.autograd.grad(loss, target, allow_unused=True)
    assert g_target is None
    assert not loss_fn.transform_to_probs(target).requires_grad


def test_window_gives_the_dense_loss() -> None:
    torch.manual_seed(2)
    edges = torch.linspace(-50.0, 50.0, 1001)  # 1000 bins, so the 6-sigma window is used
    sigma = 0.075
    logits = torch.randn(64, 1000)
    target = torch.rand(64) * 120 - 60
    sparse = F.hl_gauss_loss(logits, target, edges, sigma, reduction="none")
    p = F.hl_gauss_probs(target, edges, sigma)
    dense = -(p * torch.log_softmax(logits, -1)).sum(-1)
    torch.testing.assert_close(sparse, dense, rtol=1e-6, atol=1e-5)
    with _backend.force("dense"):
        full = F.hl_gauss_loss(logits, target, edges, sigma, reduction="none")
    torch.testing.assert_close(sparse, full, rtol=1e-6, atol=1e-5)


def test_functional_matches_module() -> None:
    loss_fn = HLGaussLoss(-4.0, 4.0, 21)
    logits, target = torch.randn(5, 21), torch.randn(5)
    f = F.hl_gauss_loss(logits, target, loss_fn.edges, loss_fn.sigma)
    torch.testing.assert_close(loss_fn(logits, target), f)
    torch.testing.assert_close(
        loss_fn.transform_to_probs(target), F.hl_gauss_probs(target, loss_fn.edges, loss_fn.sigma)
    )


# ------------------------------------------------------------------------------------------
# NaN targets
# ------------------------------------------------------------------------------------------


def test_nan_target_raises_by_default() -> None:
    loss_fn = HLGaussLoss(-1.0, 1.0, 5)
    with pytest.raises(ValueError, match="NaN"):
        loss_fn(torch.zeros(3, 5), torch.tensor([0.0, math.nan, 1.0]))
    with pytest.raises(ValueError, match="nan_policy"):
        F.hl_gauss_loss(torch.zeros(1, 5), torch.tensor([math.nan]), loss_fn.edges, 0.3)


def test_nan_policy_ignore_masks_those_elements() -> None:
    torch.manual_seed(3)
    logits = torch.randn(4, 5, requires_grad=True)
    target = torch.tensor([0.3, math.nan, -0.2, math.nan])
    loss = HLGaussLoss(-1.0, 1.0, 5, nan_policy="ignore")(logits, target)
    finite = torch.tensor([0, 2])
    ref = HLGaussLoss(-1.0, 1.0, 5)(logits[finite], target[finite])
    torch.testing.assert_close(loss, ref)
    loss.backward()
    assert torch.isfinite(logits.grad).all()
    assert (logits.grad[[1, 3]] == 0).all()
    none = HLGaussLoss(-1.0, 1.0, 5, nan_policy="ignore", reduction="none")(logits, target)
    assert none[1].item() == 0.0 and none[3].item() == 0.0
    # all NaN: an empty mean is 0, not NaN
    empty = HLGaussLoss(-1.0, 1.0, 5, nan_policy="ignore")(logits, torch.full((4,), math.nan))
    assert empty.item() == 0.0


def test_validate_args_false_skips_the_check_and_never_hides_the_nan() -> None:
    loss_fn = HLGaussLoss(-1.0, 1.0, 5, validate_args=False, reduction="none")
    out = loss_fn(torch.zeros(3, 5), torch.tensor([0.0, math.nan, 1.0]))
    assert torch.isnan(out[1])  # no garbage index, no silent zero
    assert torch.isfinite(out[[0, 2]]).all()


def test_nan_under_mask_is_not_an_error() -> None:
    loss_fn = HLGaussLoss(-1.0, 1.0, 5)
    target = torch.tensor([0.0, math.nan])
    out = loss_fn(torch.zeros(2, 5), target, mask=torch.tensor([True, False]))
    assert torch.isfinite(out)


@backend_independent
def test_bad_policy_names_raise() -> None:
    with pytest.raises(ValueError, match="nan_policy"):
        HLGaussLoss(-1.0, 1.0, 5, nan_policy="zero")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="out_of_range"):
        HLGaussLoss(-1.0, 1.0, 5, out_of_range="wrap")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------
# readout
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("lo", "hi", "k"), [(-10.0, 10.0, 51), (0.0, 100.0, 101), (-1.0, 1.0, 64)])
def test_readout_recovers_target_five_sigma_inside(lo: float, hi: float, k: int) -> None:
    loss = HLGaussLoss(lo, hi, k)
    s = loss.sigma
    y = torch.linspace(lo + 5 * s, hi - 5 * s, 2001)
    back = loss.transform_from_probs(loss.transform_to_probs(y))
    assert (back - y).abs().max().item() <= 1e-4
    # and through the logits: value(log p) is the same readout
    back2 = loss.value_from_logits(torch.log(loss.transform_to_probs(y)))
    assert (back2 - y).abs().max().item() <= 1e-4


@backend_independent
@pytest.mark.parametrize("out_of_range", ["clip", "truncate"])
def test_readout_edge_bias_is_bounded_and_documented(out_of_range: str) -> None:
    loss = HLGaussLoss(-10.0, 10.0, 51, out_of_range=out_of_range)
    width = 20 / 51
    y = torch.linspace(-10.0, 10.0, 4001)
    bias = (loss.transform_from_probs(loss.transform_to_probs(y)) - y).abs() / width
    assert bias.max().item() <= 0.7
    # the bias is real at the very ends (so the documentation is needed) ...
    assert bias[[0, -1]].min().item() >= 0.5
    # ... and the documentation says so and names the remedy
    assert "0.7 bins" in (HLGaussLoss.__doc__ or "")
    assert "padded_range" in (HLGaussLoss.__doc__ or "")


@backend_independent
def test_padded_range_removes_the_edge_bias() -> None:
    lo, hi = padded_range(-10.0, 10.0, 51)
    loss = HLGaussLoss(lo, hi, 51)
    y = torch.linspace(-10.0, 10.0, 4001)
    back = loss.transform_from_probs(loss.transform_to_probs(y))
    assert (back - y).abs().max().item() <= 1e-4
    # 5 sigma of margin on each side of the original range
    assert (-10.0 - lo) == pytest.approx(5 * loss.sigma, rel=1e-6)
