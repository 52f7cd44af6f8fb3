"""C51 projection and loss: a float64 per-atom loop reference, mass
conservation in every corner case, and TorchRL's out-of-row index_add as a regression test."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _helpers import backend_independent
from _reference import c51_bracket_ref, c51_textbook_ref, cross_entropy_ref, softmax_ref
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.overrides import TorchFunctionMode

from hlgauss_torch import C51Loss, CategoricalProjection
from hlgauss_torch import functional as F

pytestmark = pytest.mark.usefixtures("loss_backend")  # native and pure-PyTorch paths

AWKWARD = [(-64.7, 483.3, 115), (-1.0, 50.0, 255), (-10.0, 10.0, 51)]


def _inputs(b: int, k: int, seed: int, scale: float) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    q = torch.softmax(torch.randn(b, k, generator=g) * 2, -1)
    r = torch.randn(b, generator=g) * scale
    gamma = torch.rand(b, generator=g) * 0.5 + 0.5
    dones = (torch.rand(b, generator=g) < 0.25).float()
    return q, r, gamma, dones


def _rows_ref(ref, q, r, gamma, dones, *args) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.stack(
        [
            ref(qi, ri, gi, di, *args)
            for qi, ri, gi, di in zip(
                q.double().tolist(),
                r.double().tolist(),
                gamma.double().tolist(),
                dones.double().tolist(),
            )
        ]
    )


@pytest.mark.parametrize(("lo", "hi", "k"), [(-8.0, 8.0, 33), (0.0, 4.0, 9), (-1.0, 1.0, 2)])
def test_matches_textbook_loop_on_exact_supports(lo: float, hi: float, k: int) -> None:
    proj = CategoricalProjection(lo, hi, k)
    q, r, gamma, dones = _inputs(64, k, 0, scale=(hi - lo) / 3)
    # exact landings: rewards on the grid with gamma = 1, and a few outside the support
    r[:16] = torch.randint(-k, k, (16,)).float() * (hi - lo) / (k - 1)
    gamma[:16] = 1.0
    r[16:20] = torch.tensor([1e6, -1e6, hi - lo, lo - hi])
    got = proj(q, r, gamma, dones).double().numpy()
    ref = _rows_ref(c51_textbook_ref, q, r, gamma, dones, lo, hi)
    np.testing.assert_allclose(got, ref, rtol=0, atol=5e-6)


@pytest.mark.parametrize(("lo", "hi", "k"), AWKWARD)
def test_matches_loop_reference_on_awkward_supports(lo: float, hi: float, k: int) -> None:
    proj = CategoricalProjection(lo, hi, k)
    q, r, gamma, dones = _inputs(48, k, 1, scale=(hi - lo) / 3)
    r[:4] = torch.tensor([hi, lo, 1e9, -1e9])  # the clamped ends
    got = proj(q, r, gamma, dones).double().numpy()
    ref = _rows_ref(c51_bracket_ref, q, r, gamma, dones, proj.centers.double().tolist())
    np.testing.assert_allclose(got, ref, rtol=0, atol=5e-6)


def test_golden_values() -> None:
    z = torch.tensor([0.0, 1.0, 2.0])
    q = torch.tensor([[0.0, 1.0, 0.0], [0.2, 0.3, 0.5], [0.2, 0.3, 0.5], [0.2, 0.3, 0.5]])
    r = torch.tensor([0.25, 0.0, 5.0, 1.0])
    d = torch.tensor([0.0, 0.0, 0.0, 1.0])
    got = F.categorical_projection(q, r, 0.5, d, z)
    expected = torch.tensor(
        [
            [0.25, 0.75, 0.0],  # Tz = 0.75
            [0.35, 0.65, 0.0],  # Tz = 0, 0.5, 1: 0.2 + 0.15, 0.15 + 0.5
            [0.0, 0.0, 1.0],  # everything clamped to the top
            [0.0, 1.0, 0.0],  # terminal: a point mass at r = 1
        ]
    )
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-7)


@pytest.mark.parametrize(("lo", "hi", "k"), [*AWKWARD, (-8.0, 8.0, 33)])
def test_mass_conserved_in_corner_cases(lo: float, hi: float, k: int) -> None:
    proj = CategoricalProjection(lo, hi, k)
    z = proj.centers
    b = 7
    q = torch.softmax(torch.randn(b, k), -1)
    cases = {
        "on atoms": (torch.zeros(b), torch.ones(b), torch.zeros(b)),
        "shift by one atom": (torch.full((b,), float(z[1] - z[0])), torch.ones(b), torch.zeros(b)),
        "clamped top": (torch.full((b,), 10 * (hi - lo)), torch.ones(b), torch.zeros(b)),
        "clamped bottom": (torch.full((b,), -10 * (hi - lo)), torch.ones(b), torch.zeros(b)),
        "reward at top": (torch.full((b,), hi), torch.full((b,), 0.0), torch.zeros(b)),
        "terminal on atoms": (z[torch.arange(b) % k], torch.ones(b) * 0.99, torch.ones(b)),
        "terminal at ends": (
            torch.tensor([hi, lo, 1e30, -1e30, hi, lo, 0.0]),
            torch.ones(b),
            torch.ones(b),
        ),
    }
    for name, (r, g, d) in cases.items():
        out = proj(q, r, g, d)
        assert (out >= 0).all(), name
        assert (out.sum(-1) - 1).abs().max().item() <= 1e-6, name
    # a terminal row is the projection of a point mass at its reward, whatever q is
    r = torch.tensor([hi, lo, 1e30, -1e30])
    out = proj(q[:4], r, 0.99, torch.ones(4, dtype=torch.bool))
    point = torch.zeros(4, k)
    point[[0, 2], -1] = 1.0
    point[[1, 3], 0] = 1.0
    torch.testing.assert_close(out, point, rtol=0, atol=1e-6)
    # gamma = 1, reward 0: the projection is the identity
    torch.testing.assert_close(proj(q, torch.zeros(b), 1.0, torch.zeros(b)), q, rtol=0, atol=1e-7)


@settings(max_examples=50, deadline=None)
@given(
    lo=st.floats(-1e3, 0.0),
    width=st.floats(1.0, 1e3),
    k=st.integers(2, 128),
    b=st.integers(1, 6),
    scale=st.floats(0.0, 1e4),
    gamma=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**16),
)
def test_property_projection_is_a_distribution(
    lo: float, width: float, k: int, b: int, scale: float, gamma: float, seed: int
) -> None:
    proj = CategoricalProjection(lo, lo + width, k)
    g = torch.Generator().manual_seed(seed)
    q = torch.softmax(torch.randn(b, k, generator=g) * 3, -1)
    r = torch.randn(b, generator=g) * scale
    d = torch.rand(b, generator=g) < 0.3
    out = proj(q, r, gamma, d)
    assert out.shape == (b, k)
    assert (out >= 0).all() and (out.sum(-1) - 1).abs().max().item() <= 1e-5
    ref = _rows_ref(
        c51_bracket_ref, q, r, torch.full((b,), gamma), d.float(), proj.centers.double().tolist()
    )
    # float32 holds gamma * z_j to half an ulp of |z|, which moves the split between two atoms
    # by that much relative to their spacing (1.5e-5 for atoms near -257 spaced 1 apart)
    spacing = width / (k - 1)
    resolution = 2.0**-24 * max(abs(lo), abs(lo + width)) / spacing
    np.testing.assert_allclose(out.double().numpy(), ref, rtol=0, atol=5e-6 + 2 * resolution)


# ------------------------------------------------------------------------------------------
# regression: TorchRL's DistributionalDQNLoss projection (flat index_add with row offsets)
# ------------------------------------------------------------------------------------------


def torchrl_projection(
    q: torch.Tensor, r: torch.Tensor, gamma: float, support: torch.Tensor, spare_rows: int = 0
) -> torch.Tensor:
    """The flat ``index_add_`` projection of TorchRL's distributional DQN loss, re-typed.

    ``spare_rows`` extra zero rows are allocated after the batch, so that writes past the
    last row land somewhere visible instead of raising.
    """
    batch, atoms = q.shape
    vmin, vmax = support.min(), support.max()
    delta_z = (vmax - vmin) / (atoms - 1)
    tz = (r.unsqueeze(-1) + gamma * support.repeat(batch, 1)).clamp(vmin, vmax)
    b = (tz - vmin) / delta_z
    lo = b.floor().to(torch.int64)
    up = b.ceil().to(torch.int64)
    lo[(up > 0) & (lo == up)] -= 1
    up[(lo < (atoms - 1)) & (lo == up)] += 1
    m = torch.zeros(batch + spare_rows, atoms)
    offset = (torch.arange(batch) * atoms).unsqueeze(1).expand(batch, atoms)
    m.view(-1).index_add_(0, (lo + offset).reshape(-1), (q * (up.float() - b)).reshape(-1))
    m.view(-1).index_add_(0, (up + offset).reshape(-1), (q * (b - lo.float())).reshape(-1))
    return m


@pytest.mark.parametrize(("lo", "hi", "k"), [(-64.7, 483.3, 115), (-1.0, 50.0, 255)])
def test_regression_never_writes_outside_its_row(lo: float, hi: float, k: int) -> None:
    proj = CategoricalProjection(lo, hi, k)
    z = proj.centers
    q = torch.zeros(3, k)
    q[:, -1] = 1.0  # all mass on the top atom, which projects onto the clamped top end
    r = torch.tensor([0.0, 0.0, 0.0])
    # TorchRL's index lands at column K of row i, i.e. column 0 of row i + 1 (and past the
    # end of the buffer for the last row): this support does trigger the bug
    with pytest.raises((IndexError, RuntimeError), match="out of"):
        torchrl_projection(q, r, 1.0, z)
    two = torch.zeros(2, k)
    two[0, -1] = 1.0  # row 1 has no mass at all, so anything in it is a leak
    m = torchrl_projection(two, torch.zeros(2), 1.0, z, spare_rows=1)
    assert m[1].sum() > 0 and m[0].sum() < 1 - 1e-6  # row 0's mass leaked into row 1
    assert m[2].sum() == 0
    out = proj(two, torch.zeros(2), 1.0, torch.zeros(2))
    torch.testing.assert_close(out, two, rtol=0, atol=0)
    out = proj(q, r, 1.0, torch.zeros(3))
    assert (out[:, -1] == 1).all() and (out.sum(-1) == 1).all()


# ------------------------------------------------------------------------------------------
# shapes, devices, vectorisation
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [(), (5,), (2, 3), (2, 1, 4)])
def test_any_batch_shape(batch: tuple[int, ...]) -> None:
    k = 11
    proj = CategoricalProjection(-5.0, 5.0, k)
    q = torch.softmax(torch.randn(*batch, k), -1)
    r, g, d = torch.randn(batch) * 3, torch.rand(batch), torch.rand(batch) < 0.5
    out = proj(q, r, g, d)
    assert out.shape == (*batch, k)
    flat = proj(q.reshape(-1, k), r.reshape(-1), g.reshape(-1), d.reshape(-1))
    torch.testing.assert_close(out.reshape(-1, k), flat)
    # (*batch, 1) columns are accepted (SB3's replay-buffer layout)
    col = proj(q, r.unsqueeze(-1), g.unsqueeze(-1), d.unsqueeze(-1))
    torch.testing.assert_close(col, out)


def test_per_sample_discounts_equal_rowwise_scalar_discounts() -> None:
    proj = CategoricalProjection(-5.0, 5.0, 21)
    q, r, gamma, dones = _inputs(6, 21, 3, scale=2.0)
    out = proj(q, r, gamma, dones)
    for i in range(6):
        row = proj(q[i : i + 1], r[i : i + 1], float(gamma[i]), dones[i : i + 1])
        torch.testing.assert_close(out[i : i + 1], row)
    # a 0-d tensor discount is a scalar discount
    torch.testing.assert_close(proj(q, r, torch.tensor(0.9), dones), proj(q, r, 0.9, dones))


def test_no_gradient_and_dtype() -> None:
    proj = CategoricalProjection(-5.0, 5.0, 21)
    q = torch.softmax(torch.randn(4, 21, requires_grad=True), -1)
    out = proj(q, torch.zeros(4), 0.9, torch.zeros(4))
    assert not out.requires_grad
    assert out.dtype == torch.float32
    assert proj.double()(q.double(), torch.zeros(4), 0.9, torch.zeros(4)).dtype == torch.float64
    assert proj.float()(q.half(), torch.zeros(4), 0.9, torch.zeros(4)).dtype == torch.float32


@backend_independent
def test_shape_errors() -> None:
    proj = CategoricalProjection(-5.0, 5.0, 21)
    q = torch.softmax(torch.randn(4, 21), -1)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        proj(q, torch.zeros(3), 0.9, torch.zeros(4))
    with pytest.raises(ValueError, match="21 bins"):
        proj(torch.softmax(torch.randn(4, 20), -1), torch.zeros(4), 0.9, torch.zeros(4))
    with pytest.raises(ValueError, match="discounts"):
        proj(q, torch.zeros(4), torch.full((5,), 0.9), torch.zeros(4))


def test_runs_on_meta_device_so_no_host_round_trip() -> None:
    # meta tensors have no data: any .item(), .cpu() or data-dependent branch would fail
    proj = CategoricalProjection(-5.0, 5.0, 21).to("meta")
    q = torch.empty(4, 21, device="meta")
    out = proj(
        q,
        torch.empty(4, device="meta"),
        torch.empty(4, device="meta"),
        torch.empty(4, device="meta"),
    )
    assert out.device.type == "meta" and out.shape == (4, 21)


class _CountCalls(TorchFunctionMode):
    def __init__(self) -> None:
        super().__init__()
        self.n = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        self.n += 1
        return func(*args, **(kwargs or {}))


def test_no_python_loop_over_the_batch() -> None:
    proj = CategoricalProjection(-5.0, 5.0, 21)
    counts = []
    for b in (2, 257):
        q, r, gamma, dones = _inputs(b, 21, 4, scale=2.0)
        with _CountCalls() as mode:
            proj(q, r, gamma, dones)
        counts.append(mode.n)
    assert counts[0] == counts[1]


# ------------------------------------------------------------------------------------------
# C51Loss
# ------------------------------------------------------------------------------------------


def test_c51_loss_matches_reference_and_gradient() -> None:
    torch.manual_seed(5)
    loss_fn = C51Loss(-5.0, 5.0, 21, reduction="sum")
    q, r, gamma, dones = _inputs(8, 21, 5, scale=2.0)
    target = loss_fn.project(q, r, gamma, dones)
    logits = torch.randn(8, 21, requires_grad=True)
    loss = loss_fn(logits, target)
    ref = cross_entropy_ref(logits.detach().numpy(), target.double().numpy())
    assert loss.item() == pytest.approx(ref.sum(), rel=1e-6)
    loss.backward()
    grad_ref = softmax_ref(logits.detach().numpy()) - target.double().numpy()
    np.testing.assert_allclose(logits.grad.double().numpy(), grad_ref, atol=2e-6)
    x = torch.randn(3, 2, 21, dtype=torch.float64, requires_grad=True)
    p = torch.softmax(torch.randn(3, 2, 21, dtype=torch.float64), -1)
    assert torch.autograd.gradcheck(lambda v: C51Loss(-5.0, 5.0, 21)(v, p), (x,))


def test_c51_loss_uses_the_last_dimension_and_checks_shapes() -> None:
    loss_fn = C51Loss(-5.0, 5.0, 21, reduction="none")
    logits = torch.randn(2, 3, 21)
    p = torch.softmax(torch.randn(2, 3, 21), -1)
    out = loss_fn(logits, p)
    assert out.shape == (2, 3)
    ref = cross_entropy_ref(logits.numpy(), p.double().numpy())
    np.testing.assert_allclose(out.double().numpy(), ref, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match=r"\(2, 3, 21\)"):
        loss_fn(logits, p[:, :2])
    # readouts: atoms are the values; transform_to_probs is Two-Hot
    y = torch.tensor([-6.0, -1.3, 0.0, 4.99])
    back = loss_fn.transform_from_probs(loss_fn.transform_to_probs(y))
    torch.testing.assert_close(back, y.clamp(-5.0, 5.0))
    torch.testing.assert_close(loss_fn.centers, torch.linspace(-5.0, 5.0, 21))
