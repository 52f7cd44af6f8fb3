"""Two-Hot: exactness against a float64 loop, NaN targets, shapes and the gradient,
and regression tests for rlax's +1e-5 bias and TD-MPC2's top-edge wrap-around."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _helpers import backend_independent
from _reference import cross_entropy_ref, softmax_ref, two_hot_ref
from hypothesis import given, settings
from hypothesis import strategies as st

from hlgauss_torch import TwoHotLoss
from hlgauss_torch import functional as F

pytestmark = pytest.mark.usefixtures("loss_backend")  # native and pure-PyTorch paths

SUPPORTS = [
    (-10.0, 10.0, 51),
    (0.0, 1.0, 2),
    (-64.7, 483.3, 115),
    (-1.0, 50.0, 255),
    (0.0, 1e-3, 11),
]


def _mean_tol(lo: float, hi: float) -> float:
    # float32 rounding of the atoms and the target: a few ulps of the largest magnitude
    return 4 * float(np.spacing(np.float32(max(abs(lo), abs(hi)))))


@backend_independent
@pytest.mark.parametrize(("lo", "hi", "k"), SUPPORTS)
def test_probs_match_loop_reference(lo: float, hi: float, k: int) -> None:
    loss = TwoHotLoss(lo, hi, k)
    atoms = loss.centers.double().tolist()
    ys = [
        *np.linspace(lo, hi, 97, dtype=np.float32).tolist(),
        *atoms,
        lo - 1,
        hi + 1,
        1e30,
        -1e30,
        math.inf,
        -math.inf,
    ]
    p = loss.transform_to_probs(torch.tensor(ys, dtype=torch.float32)).double().numpy()
    for y, row in zip(ys, p):
        y32 = float(np.float32(y))
        np.testing.assert_allclose(row, two_hot_ref(y32, atoms), atol=1e-6, err_msg=f"y={y}")
        assert (row >= 0).all() and abs(row.sum() - 1) <= 1e-6
        assert np.count_nonzero(row) <= 2


@backend_independent
@pytest.mark.parametrize(("lo", "hi", "k"), SUPPORTS)
def test_mean_is_exactly_the_target(lo: float, hi: float, k: int) -> None:
    loss = TwoHotLoss(lo, hi, k)
    y = torch.linspace(lo, hi, 5001)
    back = loss.transform_from_probs(loss.transform_to_probs(y))
    assert (back.double() - y.double()).abs().max().item() <= _mean_tol(lo, hi)


@backend_independent
@settings(max_examples=50, deadline=None)
@given(
    lo=st.floats(-1e4, 1e4),
    width=st.floats(1e-3, 1e4),
    k=st.integers(2, 300),
    u=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=16),
)
def test_property_mean_exact_for_every_in_range_target(
    lo: float, width: float, k: int, u: list[float]
) -> None:
    hi = lo + width
    z32 = torch.linspace(lo, hi, k, dtype=torch.float64).float()
    if not bool((z32[1:] > z32[:-1]).all()):  # atoms not distinct in float32
        with pytest.raises(ValueError, match="too narrow"):
            TwoHotLoss(lo, hi, k)
        return
    loss = TwoHotLoss(lo, hi, k)
    z = loss.centers
    y = torch.clamp(z[0] + torch.tensor(u) * (z[-1] - z[0]), z[0], z[-1])
    p = loss.transform_to_probs(y)
    assert (p >= 0).all() and ((p.sum(-1) - 1).abs() <= 1e-6).all()
    back = loss.transform_from_probs(p)
    assert (back.double() - y.double()).abs().max().item() <= _mean_tol(lo, hi)


@backend_independent
def test_on_atoms_the_target_is_exactly_one_hot() -> None:
    loss = TwoHotLoss(-10.0, 10.0, 51)
    p = loss.transform_to_probs(loss.centers)
    torch.testing.assert_close(p, torch.eye(51), rtol=0, atol=0)


@backend_independent
def test_golden_values() -> None:
    z = torch.tensor([-1.0, 0.0, 1.0])
    p = F.two_hot_probs(torch.tensor([0.25, -0.75, 2.0, -5.0]), z)
    expected = torch.tensor(
        [[0.0, 0.75, 0.25], [0.75, 0.25, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
    )
    torch.testing.assert_close(p, expected, rtol=0, atol=1e-7)


@backend_independent
def test_custom_atoms() -> None:
    atoms = [-5.0, -1.0, 0.0, 0.5, 3.0, 10.0]
    loss = TwoHotLoss(centers=atoms)
    for y in [-7.0, -5.0, -2.0, 0.25, 0.5, 2.0, 9.9, 10.0, 11.0]:
        row = loss.transform_to_probs(torch.tensor([y]))[0].double().numpy()
        np.testing.assert_allclose(row, two_hot_ref(y, atoms), atol=1e-7)


# ------------------------------------------------------------------------------------------
# regression: rlax's transform_to_2hot divides by (upper - lower + 1e-5)
# ------------------------------------------------------------------------------------------


def rlax_two_hot(y: torch.Tensor, lo: float, hi: float, k: int) -> torch.Tensor:
    """rlax.transform_to_2hot, re-typed in torch."""
    y = torch.clamp(y, lo, hi)
    b = (y - lo) / (hi - lo) * (k - 1)
    lower, upper = torch.floor(b), torch.ceil(b)
    lower_value = (lower / (k - 1.0)) * (hi - lo) + lo
    upper_value = (upper / (k - 1.0)) * (hi - lo) + lo
    p_lower = (upper_value - y) / (upper_value - lower_value + 1e-5)
    p_upper = 1 - p_lower
    lower_one_hot = torch.nn.functional.one_hot(lower.long(), k) * p_lower.unsqueeze(-1)
    upper_one_hot = torch.nn.functional.one_hot(upper.long(), k) * p_upper.unsqueeze(-1)
    return lower_one_hot + upper_one_hot


@backend_independent
def test_regression_no_rlax_epsilon_bias() -> None:
    lo, hi, k = 0.0, 1e-3, 11  # atoms 1e-4 apart: rlax's 1e-5 is a 10% bias
    y = torch.linspace(lo, hi, 1001, dtype=torch.float64)
    z = torch.linspace(lo, hi, k, dtype=torch.float64)
    tol = _mean_tol(lo, hi)
    rlax_err = ((rlax_two_hot(y, lo, hi, k) * z).sum(-1) - y).abs().max().item()
    assert rlax_err > 100 * tol  # the check below would catch rlax's bias
    loss = TwoHotLoss(lo, hi, k)
    y32 = y.float()
    ours = loss.transform_from_probs(loss.transform_to_probs(y32)).double() - y32.double()
    assert ours.abs().max().item() <= tol


# ------------------------------------------------------------------------------------------
# regression: TD-MPC2's two_hot wraps mass from the top edge onto bin 0 ((idx + 1) % K)
# ------------------------------------------------------------------------------------------


def tdmpc2_two_hot(x: torch.Tensor, vmin: float, vmax: float, k: int) -> torch.Tensor:
    """TD-MPC2's math.two_hot without the symlog, re-typed."""
    bin_size = (vmax - vmin) / (k - 1)
    x = torch.clamp(x, vmin, vmax)
    bin_idx = torch.floor((x - vmin) / bin_size).long()
    bin_offset = ((x - vmin) / bin_size - bin_idx.float()).unsqueeze(-1)
    out = torch.zeros(x.size(0), k)
    out.scatter_(1, bin_idx.unsqueeze(1), 1 - bin_offset)
    out.scatter_(1, (bin_idx.unsqueeze(1) + 1) % k, bin_offset)
    return out


@backend_independent
@pytest.mark.parametrize(("lo", "hi", "k"), [(-1.0, 50.0, 255), (-64.7, 483.3, 115)])
def test_regression_no_wraparound_at_the_top_edge(lo: float, hi: float, k: int) -> None:
    top = torch.tensor([hi, hi + 1.0, 1e30, math.inf])
    assert (tdmpc2_two_hot(top, lo, hi, k)[:, 0] > 0).all()  # the bug, on this support
    loss = TwoHotLoss(lo, hi, k)
    p = loss.transform_to_probs(top)
    assert (p[:, 0] == 0).all()
    assert (p[:, -1] == 1).all()
    assert (loss.transform_from_probs(p) == loss.centers[-1]).all()
    # and the bottom edge is one-hot on bin 0
    bottom = loss.transform_to_probs(torch.tensor([lo, lo - 1.0, -math.inf]))
    assert (bottom[:, 0] == 1).all()


# ------------------------------------------------------------------------------------------
# loss, gradient, NaN policy
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(9,), (2, 3, 4), ()])
def test_loss_matches_reference(shape: tuple[int, ...]) -> None:
    torch.manual_seed(0)
    loss_fn = TwoHotLoss(-3.0, 3.0, 13, reduction="none")
    logits = torch.randn(*shape, 13) * 2
    target = torch.randn(shape) * 4
    got = loss_fn(logits, target)
    assert got.shape == shape
    atoms = loss_fn.centers.tolist()
    p = np.stack([two_hot_ref(y, atoms) for y in target.reshape(-1).tolist()])
    ref = cross_entropy_ref(logits.reshape(-1, 13).numpy(), p).reshape(shape)
    np.testing.assert_allclose(got.double().numpy(), ref, rtol=2e-6, atol=1e-5)


def test_logit_gradient_is_softmax_minus_p_and_gradcheck() -> None:
    torch.manual_seed(1)
    loss_fn = TwoHotLoss(-3.0, 3.0, 13, reduction="sum")
    logits = torch.randn(5, 2, 13, requires_grad=True)
    target = torch.randn(5, 2) * 2
    loss_fn(logits, target).backward()
    atoms = loss_fn.centers.tolist()
    p = np.stack([two_hot_ref(y, atoms) for y in target.reshape(-1).tolist()])
    ref = softmax_ref(logits.detach().reshape(-1, 13).numpy()) - p
    np.testing.assert_allclose(logits.grad.reshape(-1, 13).double().numpy(), ref, atol=2e-6)
    x = torch.randn(4, 13, dtype=torch.float64, requires_grad=True)
    t = torch.tensor([-5.0, -0.1, 0.5, 3.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda v: TwoHotLoss(-3.0, 3.0, 13)(v, t), (x,))


@pytest.mark.parametrize(("lo", "hi", "k"), SUPPORTS)
def test_loss_target_is_exact_at_every_position(lo: float, hi: float, k: int) -> None:
    """The loss's own target (read from its gradient) against the float64 loop, to float32
    resolution of the split itself: on atoms, one float32 step either side of them and in
    between, far from the support's origin too (the split must come from the atoms, not from
    (y - z_0) / spacing, whose rounding grows with the position)."""
    loss_fn = TwoHotLoss(lo, hi, k, reduction="sum")
    z = loss_fn.centers
    inf = torch.tensor(math.inf)
    y = torch.cat(
        [z, z.nextafter(-inf), z.nextafter(inf), lo + (hi - lo) * torch.rand(200), z + 0.5]
    )
    logits = torch.zeros(y.numel(), k, requires_grad=True)
    loss_fn(logits, y).backward()
    p = 1.0 / k - logits.grad.double()  # the gradient is softmax - p, softmax = 1/k
    atoms = z.double().tolist()
    ref = np.stack([two_hot_ref(v, atoms) for v in y.double().tolist()])
    np.testing.assert_allclose(p.numpy(), ref, rtol=0, atol=2e-7)


def test_target_is_detached() -> None:
    target = torch.randn(3, requires_grad=True)
    loss = TwoHotLoss(-3.0, 3.0, 13)(torch.randn(3, 13, requires_grad=True), target)
    assert torch.autograd.grad(loss, target, allow_unused=True) == (None,)


def test_nan_policy() -> None:
    logits = torch.randn(3, 13, requires_grad=True)
    t = torch.tensor([0.1, math.nan, 2.0])
    with pytest.raises(ValueError, match="NaN"):
        TwoHotLoss(-3.0, 3.0, 13)(logits, t)
    ignored = TwoHotLoss(-3.0, 3.0, 13, nan_policy="ignore")(logits, t)
    ref = TwoHotLoss(-3.0, 3.0, 13)(logits[[0, 2]], t[[0, 2]])
    torch.testing.assert_close(ignored, ref)
    ignored.backward()
    assert torch.isfinite(logits.grad).all() and (logits.grad[1] == 0).all()
    raw = TwoHotLoss(-3.0, 3.0, 13, validate_args=False, reduction="none")(logits, t)
    assert torch.isnan(raw[1]) and torch.isfinite(raw[[0, 2]]).all()
