"""Module behaviour shared by the losses: buffers and state_dict, the global RNG,
reduction / weight / mask, low precision and autocast, shapes."""

from __future__ import annotations

import copy
import io
import math

import numpy as np
import pytest
import torch
from _helpers import backend_independent
from _reference import cross_entropy_ref, hl_gauss_ref

from hlgauss_torch import C51Loss, CategoricalHead, CategoricalProjection, HLGaussLoss, TwoHotLoss
from hlgauss_torch import functional as F

pytestmark = pytest.mark.usefixtures("loss_backend")  # native and pure-PyTorch paths

K = 21


def _losses() -> list[torch.nn.Module]:
    return [HLGaussLoss(-5.0, 5.0, K), TwoHotLoss(-5.0, 5.0, K), C51Loss(-5.0, 5.0, K)]


def _target_for(loss: torch.nn.Module, batch: tuple[int, ...], seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    if isinstance(loss, C51Loss):
        return torch.softmax(torch.randn(*batch, K, generator=g), -1)
    return torch.randn(batch, generator=g) * 3


# ------------------------------------------------------------------------------------------
# buffers, state_dict, no global RNG
# ------------------------------------------------------------------------------------------


@backend_independent
@pytest.mark.parametrize("loss", _losses(), ids=lambda m: type(m).__name__)
def test_constants_are_buffers(loss: torch.nn.Module) -> None:
    buffers = dict(loss.named_buffers())
    assert "centers" in buffers and ("edges" in buffers) == isinstance(loss, HLGaussLoss)
    assert list(loss.parameters()) == []
    d = copy.deepcopy(loss).double()
    assert all(b.dtype == torch.float64 for b in d.buffers())
    m = copy.deepcopy(loss).to("meta")
    assert all(b.device.type == "meta" for b in m.buffers())


@backend_independent
@pytest.mark.parametrize("cast", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize(
    "module",
    [
        *_losses(),
        CategoricalProjection(-5.0, 5.3, K),
        CategoricalHead(4, torch.linspace(-5, 5.3, K)),
    ],
    ids=lambda m: type(m).__name__,
)
def test_narrow_casts_keep_the_support_exact(module: torch.nn.Module, cast: torch.dtype) -> None:
    """``.half()``/``.to(bfloat16)`` on a model must not round the bins (a silent wrong loss)."""
    before = {n: b.clone() for n, b in module.named_buffers()}
    narrow = copy.deepcopy(module).to(cast)
    for name, buf in narrow.named_buffers():
        assert buf.dtype == before[name].dtype and torch.equal(buf, before[name])
    moved = copy.deepcopy(module).to(cast).to("meta")  # device moves still apply
    assert all(b.device.type == "meta" for b in moved.buffers())
    assert all(p.dtype == cast for p in narrow.parameters())  # a head's weights do get cast


@backend_independent
def test_projection_centers_are_a_buffer() -> None:
    proj = CategoricalProjection(-5.0, 5.0, K)
    assert "centers" in dict(proj.named_buffers())
    assert proj.double().centers.dtype == torch.float64


@pytest.mark.parametrize("loss", _losses(), ids=lambda m: type(m).__name__)
def test_state_dict_round_trip(loss: torch.nn.Module) -> None:
    buf = io.BytesIO()
    torch.save(loss.state_dict(), buf)
    buf.seek(0)
    fresh = type(loss)(-5.0, 5.0, K)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    for (n1, b1), (n2, b2) in zip(loss.named_buffers(), fresh.named_buffers()):
        assert n1 == n2 and torch.equal(b1, b2)
    logits = torch.randn(4, K)
    target = _target_for(loss, (4,))
    torch.testing.assert_close(loss(logits, target), fresh(logits, target), rtol=0, atol=0)
    # and inside a model
    model = torch.nn.ModuleDict({"head": CategoricalHead.for_loss(3, loss), "loss": loss})
    sd = model.state_dict()
    assert "loss.centers" in sd and "head.centers" in sd


def test_constructors_do_not_touch_the_global_rng() -> None:
    torch.manual_seed(123)
    state = torch.get_rng_state()
    HLGaussLoss(-5.0, 5.0, K)
    HLGaussLoss(edges=[0.0, 1.0, 2.0, 4.0], sigma=0.3, out_of_range="truncate")
    TwoHotLoss(-5.0, 5.0, K)
    C51Loss(-5.0, 5.0, K)
    CategoricalProjection(-5.0, 5.0, K)
    assert torch.equal(torch.get_rng_state(), state)
    # nor do the forward passes
    for loss in _losses():
        loss(torch.zeros(3, K), _target_for(loss, (3,)))
    assert torch.equal(torch.get_rng_state(), state)


@backend_independent
@pytest.mark.parametrize("loss", _losses(), ids=lambda m: type(m).__name__)
def test_extra_repr(loss: torch.nn.Module) -> None:
    r = repr(loss)
    assert "min_value=-5" in r and "max_value=5" in r and f"num_bins={K}" in r
    assert "reduction='mean'" in r


def test_double_module_computes_in_float64() -> None:
    loss = HLGaussLoss(-5.0, 5.0, K).double()
    logits = torch.randn(3, K, dtype=torch.float64)
    target = torch.tensor([0.1, -2.0, 4.5], dtype=torch.float64)
    out = loss(logits, target)
    assert out.dtype == torch.float64
    edges = loss.edges.tolist()
    ref = cross_entropy_ref(
        logits.numpy(), np.stack([hl_gauss_ref(y, edges, loss.sigma) for y in target.tolist()])
    ).mean()
    assert abs(out.item() - ref) < 1e-12


def test_half_module_still_works() -> None:
    for loss in _losses():
        h = copy.deepcopy(loss).half()
        logits = torch.randn(4, K).half()
        t = _target_for(loss, (4,))
        out = h(logits, t.half())
        assert out.dtype == torch.float32 and torch.isfinite(out)
        assert h.value_from_logits(logits).dtype == torch.float32
        # the same loss as the float32 module on the same (rounded) inputs
        torch.testing.assert_close(out, loss(logits.float(), t.half().float()))


# ------------------------------------------------------------------------------------------
# reduction, weight, mask
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss, C51Loss])
def test_reductions(cls) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(0)
    none = cls(-5.0, 5.0, K, reduction="none")
    logits = torch.randn(3, 4, K)
    t = _target_for(none, (3, 4))
    per = none(logits, t)
    assert per.shape == (3, 4)
    torch.testing.assert_close(cls(-5.0, 5.0, K, reduction="sum")(logits, t), per.sum())
    torch.testing.assert_close(cls(-5.0, 5.0, K)(logits, t), per.mean())
    assert cls(-5.0, 5.0, K)(logits, t).ndim == 0


@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss, C51Loss])
def test_weight_and_mask(cls) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(1)
    none = cls(-5.0, 5.0, K, reduction="none")
    logits = torch.randn(6, K, requires_grad=True)
    t = _target_for(none, (6,))
    w = torch.rand(6)
    mask = torch.tensor([True, False, True, True, False, True])
    per = none(logits, t).detach()
    torch.testing.assert_close(none(logits, t, weight=w), per * w)
    torch.testing.assert_close(
        cls(-5.0, 5.0, K, reduction="sum")(logits, t, weight=w, mask=mask), (per * w)[mask].sum()
    )
    # "mean" with a mask divides by the number of kept elements
    torch.testing.assert_close(cls(-5.0, 5.0, K)(logits, t, mask=mask), per[mask].mean())
    torch.testing.assert_close(cls(-5.0, 5.0, K)(logits, t, weight=w), (per * w).mean())
    masked = none(logits, t, mask=mask)
    assert (masked[~mask] == 0).all()
    # an empty mask gives 0, not NaN
    assert cls(-5.0, 5.0, K)(logits, t, mask=torch.zeros(6, dtype=torch.bool)).item() == 0.0
    # (*batch, 1) masks and weights are accepted
    torch.testing.assert_close(
        none(logits, t, weight=w.unsqueeze(-1), mask=mask.unsqueeze(-1)), per * w * mask
    )


@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss, C51Loss])
def test_nan_under_the_mask_does_not_leak(cls) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(2)
    loss_fn = cls(-5.0, 5.0, K, reduction="sum")
    logits = torch.randn(4, K, requires_grad=True)
    t = _target_for(loss_fn, (4,)).clone()
    w = torch.rand(4)
    mask = torch.tensor([True, False, True, False])
    t[1] = math.nan  # NaN target under the mask
    t[3] = math.inf if not isinstance(loss_fn, C51Loss) else math.nan
    w[1] = math.nan  # and a NaN weight
    w[3] = math.inf
    loss = loss_fn(logits, t, weight=w, mask=mask)
    assert torch.isfinite(loss)
    loss.backward()
    assert torch.isfinite(logits.grad).all()
    assert (logits.grad[~mask] == 0).all()
    keep = torch.tensor([0, 2])
    ref = loss_fn(logits[keep].detach(), t[keep], weight=w[keep])
    torch.testing.assert_close(loss.detach(), ref)


def test_mask_must_be_bool_and_shaped() -> None:
    loss = HLGaussLoss(-5.0, 5.0, K)
    with pytest.raises(TypeError, match="bool"):
        loss(torch.zeros(3, K), torch.zeros(3), mask=torch.ones(3))
    with pytest.raises(ValueError, match=r"mask has shape \(2,\)"):
        loss(torch.zeros(3, K), torch.zeros(3), mask=torch.ones(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="weight"):
        loss(torch.zeros(3, K), torch.zeros(3), weight=torch.ones(3, 2))


# ------------------------------------------------------------------------------------------
# low precision and autocast
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss, C51Loss])
def test_low_precision_logits_give_a_float32_loss(cls, dtype) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(3)
    loss_fn = cls(-5.0, 5.0, K)
    logits = (torch.randn(8, K) * 4).to(dtype).requires_grad_()
    t = _target_for(loss_fn, (8,))
    out = loss_fn(logits, t)
    assert out.dtype == torch.float32
    # computed in float32 from the (rounded) low-precision logits
    ref = loss_fn(logits.detach().float(), t)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    out.backward()
    assert logits.grad.dtype == dtype and torch.isfinite(logits.grad).all()
    assert loss_fn.value_from_logits(logits).dtype == torch.float32


@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss, C51Loss])
def test_autocast(cls) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(4)
    loss_fn = cls(-5.0, 5.0, K)
    lin = torch.nn.Linear(8, K)
    x = torch.randn(16, 8)
    t = _target_for(loss_fn, (16,))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = lin(x)
        assert logits.dtype == torch.bfloat16
        out = loss_fn(logits, t)
        val = loss_fn.value_from_logits(logits)
    assert out.dtype == torch.float32 and val.dtype == torch.float32
    torch.testing.assert_close(out, loss_fn(logits.float(), t), rtol=0, atol=0)
    out.backward()
    assert lin.weight.grad is not None and torch.isfinite(lin.weight.grad).all()


@backend_independent
def test_low_precision_targets_are_upcast() -> None:
    loss = HLGaussLoss(-5.0, 5.0, K)
    t16 = torch.tensor([0.1, 2.3, -4.9]).half()
    p = loss.transform_to_probs(t16)
    assert p.dtype == torch.float32
    torch.testing.assert_close(p, loss.transform_to_probs(t16.float()))


# ------------------------------------------------------------------------------------------
# shapes and errors
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss])
def test_sequence_layout_is_per_element(cls) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(5)
    none = cls(-5.0, 5.0, K, reduction="none")
    logits = torch.randn(4, 3, K)  # (B, T, K)
    t = torch.randn(4, 3) * 2  # (B, T)
    per = none(logits, t)
    assert per.shape == (4, 3)
    flat = none(logits.reshape(12, K), t.reshape(12))
    torch.testing.assert_close(per.reshape(12), flat)
    # optax-style axis test: the bins are found on the last axis whatever the layout
    moved = none(logits.transpose(0, 1), t.transpose(0, 1))
    torch.testing.assert_close(moved, per.transpose(0, 1))
    # (B, 1, K) is a batch of length-1 sequences, not one class
    single = none(logits[:, :1], t[:, :1])
    assert single.shape == (4, 1) and (single > 0).all()


@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss])
def test_sb3_column_layout(cls) -> None:  # type: ignore[no-untyped-def]
    none = cls(-5.0, 5.0, K, reduction="none")
    logits, t = torch.randn(5, K), torch.randn(5)
    torch.testing.assert_close(none(logits, t.unsqueeze(-1)), none(logits, t))
    assert none.transform_to_probs(t).shape == (5, K)
    assert none.transform_from_probs(none.transform_to_probs(t)).shape == (5,)
    assert none.value_from_logits(logits).shape == (5,)


@pytest.mark.parametrize("cls", [HLGaussLoss, TwoHotLoss])
def test_shape_mismatch_raises_with_both_shapes(cls) -> None:  # type: ignore[no-untyped-def]
    loss = cls(-5.0, 5.0, K)
    for logits_shape, target_shape in [
        ((4, 3, K), (4,)),
        ((4, K), (3,)),
        ((4, K), (4, 2)),
        ((4, 3, K), (3, 4)),
        ((4, K), (1, 4)),
    ]:
        with pytest.raises(ValueError) as info:
            loss(torch.zeros(logits_shape), torch.zeros(target_shape))
        msg = str(info.value)
        assert str(tuple(target_shape)) in msg and str(logits_shape[:-1]).rstrip(")") in msg
    with pytest.raises(ValueError, match=f"support has {K} bins"):
        loss(torch.zeros(4, K + 1), torch.zeros(4))
    with pytest.raises(ValueError, match="scalar"):
        loss(torch.tensor(1.0), torch.tensor(0.0))
    with pytest.raises(ValueError, match=f"{K} bins"):
        loss.transform_from_probs(torch.zeros(4, K - 1))
    with pytest.raises(ValueError, match=f"{K} bins"):
        loss.value_from_logits(torch.zeros(4, K - 1))


@backend_independent
def test_diagnostics_are_tensors() -> None:
    loss = HLGaussLoss(-1.0, 1.0, 5)
    frac = loss.out_of_support_fraction(torch.tensor([-2.0, 0.0, 0.5, 3.0, math.nan]))
    assert isinstance(frac, torch.Tensor) and frac.ndim == 0
    assert frac.item() == pytest.approx(0.6)
    ent = F.categorical_entropy(torch.zeros(3, 4))
    torch.testing.assert_close(ent, torch.full((3,), math.log(4)))
    peaked = F.categorical_entropy(torch.tensor([[100.0, 0.0, 0.0]]))
    assert peaked.item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("kind", ["range", "custom"])
def test_load_state_dict_of_another_support_rebuilds_it(kind: str) -> None:
    # Loading a loss built on another support (same K) must not keep the old sigma or support:
    # the loaded module must compute exactly what the saved one did.
    if kind == "range":
        saved = HLGaussLoss(0.0, 100.0, K, sigma=9.0)
    else:
        edges = torch.cat([torch.linspace(-5.0, 0.0, K), torch.tensor([7.0])])
        saved = HLGaussLoss(edges=edges, sigma=0.2)
    fresh = HLGaussLoss(-5.0, 5.0, K)
    fresh.load_state_dict(saved.state_dict())
    assert fresh.sigma == saved.sigma and fresh.support == saved.support
    logits = torch.randn(6, K)
    target = torch.tensor([-6.0, -1.0, 0.3, 3.0, 42.0, 150.0])
    torch.testing.assert_close(fresh(logits, target), saved(logits, target), rtol=0, atol=0)
    torch.testing.assert_close(
        fresh.transform_to_probs(target), saved.transform_to_probs(target), rtol=0, atol=0
    )
    two_hot, other = TwoHotLoss(0.0, 100.0, K), TwoHotLoss(centers=torch.linspace(-1.0, 1.0, K))
    other.load_state_dict(two_hot.state_dict())
    torch.testing.assert_close(other(logits, target), two_hot(logits, target), rtol=0, atol=0)


def test_modules_pickle_whole() -> None:
    # torch.save(module) pickles the load hook too: it must be a module-level function.
    for loss in _losses():
        buf = io.BytesIO()
        torch.save(loss, buf)
        buf.seek(0)
        back = torch.load(buf, weights_only=False)
        logits, target = torch.randn(4, K), _target_for(loss, (4,))
        torch.testing.assert_close(back(logits, target), loss(logits, target), rtol=0, atol=0)


@pytest.mark.parametrize("loss", _losses(), ids=lambda m: type(m).__name__)
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
@pytest.mark.parametrize("rows", [6, 4000], ids=["dense", "window"])
def test_nan_and_inf_logits_under_the_mask_do_not_leak(
    loss: torch.nn.Module, reduction: str, rows: int
) -> None:
    loss = copy.deepcopy(loss)
    loss.reduction = reduction
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(rows, K, generator=g)
    target = _target_for(loss, (rows,), seed=4)
    mask = torch.ones(rows, dtype=torch.bool)
    mask[1] = mask[3] = False
    dirty = logits.clone()
    dirty[1] = float("nan")
    dirty[3, 0] = float("inf")
    dirty.requires_grad_()
    weight = torch.rand(rows, generator=g)
    weight[1] = float("nan")
    out = loss(dirty, target, weight=weight, mask=mask)
    out.sum().backward()
    assert dirty.grad is not None
    assert torch.isfinite(out).all() and torch.isfinite(dirty.grad).all()
    assert (dirty.grad[~mask] == 0).all()
    # the unmasked rows get what they get without the masked ones
    clean = logits[mask].clone().requires_grad_()
    ref = loss(clean, target[mask], weight=weight[mask])
    if reduction == "none":
        torch.testing.assert_close(out[mask], ref)
        assert (out[~mask] == 0).all()
    else:
        torch.testing.assert_close(out, ref)
    ref.sum().backward()
    torch.testing.assert_close(dirty.grad[mask], clean.grad)
