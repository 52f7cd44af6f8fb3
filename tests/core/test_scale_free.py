"""Supports for values of unknown scale: HL-Gauss where the bins are uniform, DreamerV3's
symexp Two-Hot with a zero-initialised head, and the readout that sums in mirrored pairs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _helpers import backend_independent

from hlgauss_torch import (
    CategoricalHead,
    HLGaussLoss,
    HTransform,
    Support,
    SymlogTransform,
    TwoHotLoss,
    _backend,
    functional,
    native,
    symexp,
    transformed_edges,
)

pytestmark = pytest.mark.usefixtures("loss_backend")

# locations across +-3000: both signs, every order of magnitude, the ends
LOCATIONS = sorted(
    {0.0, 3000.0, -3000.0}
    | {s * 10.0 ** float(e) for s in (-1.0, 1.0) for e in np.linspace(-3, math.log10(2999), 23)}
)


def _top6(p: torch.Tensor) -> torch.Tensor:
    return p.topk(6, dim=-1).values.sum(-1)


def _gauss_ref(u: float, grid: np.ndarray, sigma: float) -> np.ndarray:
    """HL-Gauss of a clipped target ``u`` on uniform ``grid`` edges, in float64."""
    u = min(max(u, grid[0]), grid[-1])
    cdf = np.array([0.5 * math.erfc(-(g - u) / (sigma * math.sqrt(2.0))) for g in grid])
    mass = np.diff(cdf)
    return mass / mass.sum()


# --------------------------------------------------------------------------------------------
# HL-Gauss on non-uniform edges: the Gaussian lives where the bins are uniform
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "support",
    [
        Support.from_transform(-3000.0, 3000.0, 101, SymlogTransform()),
        Support.from_transform(-3000.0, 3000.0, 101, HTransform()),
        Support.symexp(255, kind="edges"),
    ],
    ids=["symlog", "h", "symexp"],
)
def test_transformed_edges_put_the_mass_on_about_six_bins(support: Support) -> None:
    loss_fn = HLGaussLoss(edges=support)
    y = torch.tensor(LOCATIONS)
    p = loss_fn.transform_to_probs(y)
    assert (_top6(p) >= 0.99).all(), _top6(p).min()
    torch.testing.assert_close(p.sum(-1), torch.ones(len(LOCATIONS)))
    # the same in the loss: its targets are the probabilities above, on every implementation
    logits = torch.randn(len(LOCATIONS), support.num_bins, dtype=torch.float64).float()
    ref = -(p * logits.log_softmax(-1)).sum(-1)
    per_row = HLGaussLoss(edges=support, reduction="none")
    for layout in ("dense", "window", "native_edges", "default"):
        with _backend.force(layout):
            got = per_row(logits, y)
        torch.testing.assert_close(got, ref, rtol=2e-5, atol=2e-5)


@backend_independent
def test_plain_transformed_edges_no_longer_smear_a_target_near_zero() -> None:
    # the edges as a tensor (no transform remembered): the piecewise-linear map through them
    edges = transformed_edges(-3000.0, 3000.0, 101, SymlogTransform())
    p = HLGaussLoss(edges=edges).transform_to_probs(torch.tensor(LOCATIONS))
    assert (_top6(p) >= 0.99).all(), _top6(p).min()


@backend_independent
def test_arbitrary_edges_put_the_mass_on_about_six_bins() -> None:
    g = torch.Generator().manual_seed(0)
    widths = torch.rand(80, generator=g, dtype=torch.float64) ** 4 * 50 + 1e-3
    edges = torch.cat([torch.zeros(1, dtype=torch.float64), widths.cumsum(0)]) - 300.0
    loss_fn = HLGaussLoss(edges=edges.float())
    lo, hi = float(edges[0]), float(edges[-1])
    y = torch.cat([torch.linspace(lo, hi, 200), loss_fn.centers])
    p = loss_fn.transform_to_probs(y)
    assert (_top6(p) >= 0.99).all(), _top6(p).min()
    assert loss_fn.sigma == pytest.approx(0.75)  # in bins


@backend_independent
def test_symlog_target_is_the_gaussian_in_symlog_space() -> None:
    support = Support.from_transform(-3000.0, 3000.0, 51, SymlogTransform(), dtype=torch.float64)
    loss_fn = HLGaussLoss(edges=support, sigma_ratio=0.75)
    grid = np.asarray([math.copysign(math.log1p(abs(e)), e) for e in support.edges.tolist()])
    du = (grid[-1] - grid[0]) / 51
    assert loss_fn.sigma == pytest.approx(0.75 * du)
    for y in [-5000.0, -3000.0, -17.0, -0.3, 0.0, 1e-4, 2.5, 999.0, 3000.0, 1e6]:
        got = loss_fn.transform_to_probs(torch.tensor([y], dtype=torch.float64))[0]
        want = _gauss_ref(math.copysign(math.log1p(abs(y)), y), grid, 0.75 * du)
        np.testing.assert_allclose(got.numpy(), want, atol=1e-12)


@pytest.mark.parametrize("out_of_range", ["clip", "truncate"])
def test_non_uniform_loss_is_finite_for_every_target(out_of_range: str) -> None:
    loss_fn = HLGaussLoss.symexp(101, out_of_range=out_of_range, reduction="none")
    y = torch.tensor([0.0, -1e30, 1e30, float("inf"), -float("inf"), 5e8, 1.0])
    logits = torch.randn(7, 101, requires_grad=True)
    loss = loss_fn(logits, y)
    assert torch.isfinite(loss).all()
    loss.sum().backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()
    p = loss_fn.transform_to_probs(y)
    torch.testing.assert_close(p.sum(-1), torch.ones(7))
    with pytest.raises(ValueError, match="NaN"):
        HLGaussLoss.symexp(101)(torch.zeros(1, 101), torch.tensor([float("nan")]))


@backend_independent
def test_uniform_space_of_a_support() -> None:
    s = Support.from_edges([0.0, 1.0, 3.0])
    assert s.grid is not None and s.grid.tolist() == [0.0, 1.0, 2.0] and s.grid_width == 1.0
    u = s.to_grid(torch.tensor([-1.0, 0.0, 0.5, 1.0, 2.0, 3.0, 5.0, float("inf")]))
    assert u.tolist() == [-1.0, 0.0, 0.5, 1.0, 1.5, 2.0, 3.0, float("inf")]
    assert torch.isnan(s.to_grid(torch.tensor([float("nan")]))).all()
    uniform = Support.uniform(-10.0, 10.0, 51)
    assert uniform.grid is None and uniform.grid_width == uniform.mean_width
    assert Support.symexp(255).grid is None  # centres: Two-Hot does not use it
    t = Support.from_transform(-100.0, 100.0, 4, SymlogTransform())
    assert t.edges is not None
    assert [round(v, 3) for v in t.edges.tolist()] == [-100.0, -9.05, 0.0, 9.05, 100.0]
    assert t.to_grid(t.edges).tolist() == pytest.approx(t.grid.tolist(), abs=1e-6)


@backend_independent
def test_transform_is_checked_and_kept() -> None:
    with pytest.raises(ValueError, match="not uniform in SymlogTransform"):
        Support.from_edges([0.0, 1.0, 2.0, 3.0], transform=SymlogTransform())
    with pytest.raises(TypeError, match="forward and inverse"):
        Support.from_edges([0.0, 1.0, 3.0], transform=object())  # type: ignore[arg-type]
    a = Support.from_transform(-10.0, 10.0, 8, SymlogTransform())
    plain = Support.from_edges(a.values)
    assert a != plain and a == Support.from_transform(-10.0, 10.0, 8, SymlogTransform())
    assert "transform=SymlogTransform()" in repr(a)
    # a state dict keeps the construction: the loaded support has the transform again
    loss_fn = HLGaussLoss.symexp(31)
    fresh = HLGaussLoss.symexp(31)
    fresh.load_state_dict(loss_fn.state_dict())
    assert fresh.support == loss_fn.support and fresh.support.transform == SymlogTransform()
    with pytest.raises(ValueError, match="non-uniform"):
        a.grow(above=1)


# --------------------------------------------------------------------------------------------
# DreamerV3: Two-Hot on symexp(linspace(-20, 20, 255)), its readout and its head
# --------------------------------------------------------------------------------------------

# DreamerV3's bins are b_j = symexp(20 (j - 127) / 127); the values below are written from
# that formula (b_131 = expm1(80/127), b_132 = expm1(100/127), b_156 = expm1(580/127),
# b_157 = expm1(600/127)) and its Two-Hot weights (b_hi - y) / (b_hi - b_lo) on the lower
# bin and (y - b_lo) / (b_hi - b_lo) on the upper one.
DREAMER_FIXTURES = [
    # target, {bin: weight}
    (0.0, {127: 1.0}),
    (1.0, {131: 0.61732907870, 132: 0.38267092130}),
    (100.0, {156: 0.71052926062, 157: 0.28947073938}),
    (-100.0, {97: 0.28947073938, 98: 0.71052926062}),
    (1e9, {254: 1.0}),  # beyond symexp(20) = 4.85e8: clipped to the last bin
]


@backend_independent
def test_symexp_support_is_dreamers_bins() -> None:
    s = Support.symexp(255)
    c = s.centers.double()
    ref = symexp(torch.linspace(-20.0, 20.0, 255, dtype=torch.float64))
    torch.testing.assert_close(c, ref.float().double(), rtol=0, atol=1e-15)  # ref[127]: 3e-16
    assert c[127].item() == 0.0 and bool((s.centers == -s.centers.flip(0)).all())
    assert c[131].item() == pytest.approx(0.8774627417, rel=1e-7)
    assert c[157].item() == pytest.approx(111.663944899, rel=1e-7)
    assert s.max_value == pytest.approx(4.851651954e8, rel=1e-7)
    # an even count: symexp(+-20/3) = +-(exp(20/3) - 1) next to the middle
    assert Support.symexp(4).centers.tolist() == pytest.approx(
        [-4.851652e8, -784.772, 784.772, 4.851652e8], rel=1e-6
    )


@pytest.mark.parametrize(("target", "weights"), DREAMER_FIXTURES)
def test_symexp_two_hot_matches_dreamerv3(target: float, weights: dict[int, float]) -> None:
    loss_fn = TwoHotLoss.symexp(255)
    p = loss_fn.transform_to_probs(torch.tensor([target]))[0]
    want = torch.zeros(255, dtype=torch.float64)
    for j, w in weights.items():
        want[j] = w
    torch.testing.assert_close(p.double(), want, rtol=0, atol=2e-6)
    readout = loss_fn.transform_from_probs(p).item()
    assert readout == pytest.approx(min(target, loss_fn.max_value), rel=1e-6, abs=1e-7)
    # a uniform prediction costs log(255) whatever the target
    loss = loss_fn(torch.zeros(1, 255), torch.tensor([target]))
    assert loss.item() == pytest.approx(math.log(255), rel=1e-6)


def test_symexp_readout_is_exactly_zero_at_initialisation() -> None:
    loss_fn = TwoHotLoss.symexp(255)
    zeros = torch.zeros(4096, 255)
    assert (loss_fn.value_from_logits(zeros) == 0).all()
    assert (loss_fn.transform_from_probs(zeros.softmax(-1)) == 0).all()
    with torch.no_grad():  # a batch large enough for the native readout
        assert (loss_fn.value_from_logits(zeros) == 0).all()
    # the same through explicit centres (a support of them is non-uniform): no -0.25
    plain = TwoHotLoss(centers=loss_fn.centers)
    assert plain.value_from_logits(torch.zeros(255)).item() == 0.0
    s = loss_fn.support
    assert functional.value_from_logits(zeros[:3], s.centers, support=s).tolist() == [0.0] * 3
    # float64 and even bin counts too
    for support in (Support.symexp(256), Support.symexp(255, dtype=torch.float64)):
        z = torch.zeros(2, support.num_bins, dtype=support.dtype)
        got = functional.value_from_logits(z, support.centers, support=support)
        assert (got == 0).all()
    # HL-Gauss on symexp edges: its bin centres are symmetric as well
    hl = HLGaussLoss.symexp(255)
    assert (hl.value_from_logits(torch.zeros(5, 255)) == 0).all()


def test_paired_readout_is_as_accurate_as_the_plain_sum() -> None:
    s = Support.symexp(255)
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(512, 255, generator=g) * 3
    ref = torch.softmax(logits.double(), -1) @ s.centers.double()
    got = functional.value_from_logits(logits, s.centers, support=s).double()
    plain = (torch.softmax(logits, -1) @ s.centers).double()
    err, plain_err = (got - ref).abs().max(), (plain - ref).abs().max()
    assert err <= plain_err * 1.01 + 1e-6, (err, plain_err)
    # differentiable, with the gradient of the plain sum
    x = logits[:4].clone().requires_grad_(True)
    functional.value_from_logits(x, s.centers, support=s).sum().backward()
    y = logits[:4].double().requires_grad_(True)
    (torch.softmax(y, -1) @ s.centers.double()).sum().backward()
    assert x.grad is not None and y.grad is not None
    torch.testing.assert_close(x.grad.double(), y.grad, rtol=1e-4, atol=1e-2)


def test_balanced_readout_never_takes_the_kernel() -> None:
    assert _backend.pick("balanced_expected_value", "cpu", torch.float32, 1 << 20) == "pytorch"
    if native.available():
        with torch.no_grad(), _backend.force(native=True):
            assert _backend.pick("expected_value", "cpu", torch.float32, 1 << 20) == "native"


def test_head_is_zero_initialised_on_scale_free_supports() -> None:
    loss_fn = TwoHotLoss.symexp(255)
    head = CategoricalHead.for_loss(16, loss_fn, n_outputs=3)
    assert (head.linear.weight == 0).all() and (head.linear.bias == 0).all()
    logits = head(torch.randn(8, 16))
    assert (head.value_from_logits(logits) == 0).all()
    assert (CategoricalHead(16, Support.symexp(255)).linear.weight == 0).all()
    assert (CategoricalHead.for_loss(16, HLGaussLoss.symexp(101)).linear.weight == 0).all()
    # an explicit choice wins; uniform supports keep PyTorch's initialisation by default
    assert (CategoricalHead.for_loss(16, loss_fn, zero_init=False).linear.weight != 0).any()
    uniform = TwoHotLoss(-10.0, 10.0, 51)
    assert (CategoricalHead.for_loss(16, uniform).linear.weight != 0).any()
    zeroed = CategoricalHead.for_loss(16, uniform, zero_init=True)
    assert (zeroed.linear.weight == 0).all() and (zeroed.linear.bias == 0).all()
    started = CategoricalHead.for_loss(16, loss_fn, init_value=250.0)  # bias from init_value
    assert (started.linear.weight == 0).all()
    value = started.value_from_logits(started(torch.randn(2, 16)))
    torch.testing.assert_close(value, torch.full((2,), 250.0), rtol=1e-3, atol=0)
    with pytest.raises(TypeError, match="zero_init"):
        CategoricalHead(16, uniform.support, zero_init=1)  # type: ignore[arg-type]


def test_symexp_two_hot_trains_at_any_scale() -> None:
    # the same few steps learn a constant at 1e-2 and at 1e5 without choosing a range
    for scale in (1e-2, 1e5):
        torch.manual_seed(0)
        loss_fn = TwoHotLoss.symexp(255)
        head = CategoricalHead.for_loss(4, loss_fn)
        opt = torch.optim.Adam(head.parameters(), lr=0.1)
        x, y = torch.ones(32, 4), torch.full((32,), 3.0 * scale)
        for _ in range(150):
            opt.zero_grad()
            loss_fn(head(x), y).backward()
            opt.step()
        pred = head.value_from_logits(head(x[:1])).item()
        assert pred == pytest.approx(3.0 * scale, rel=0.05)


def test_scale_free_losses_compile_without_graph_breaks() -> None:
    loss_fn = HLGaussLoss.symexp(101)
    logits = torch.randn(8, 101, requires_grad=True)
    y = torch.randn(8) * 100

    def step(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return loss_fn(x, t) + loss_fn.value_from_logits(x).sum()

    got = torch.compile(step, fullgraph=True)(logits, y)
    torch.testing.assert_close(got, step(logits, y), rtol=1e-5, atol=1e-3)


def test_symlog_hl_gauss_readout_bias_is_as_documented() -> None:
    # about 1 % of 1 + |y| too large in magnitude (the Gaussian lives in symlog space)
    loss_fn = HLGaussLoss(edges=Support.from_transform(-3000.0, 3000.0, 101, SymlogTransform()))
    y = torch.linspace(-1000.0, 1000.0, 2001)
    err = loss_fn.transform_from_probs(loss_fn.transform_to_probs(y)) - y
    rel = err.abs() / (1 + y.abs())
    assert rel.max() < 0.012
    assert (err * y.sign() >= -1e-3 * (1 + y.abs())).all()  # outwards, not inwards
