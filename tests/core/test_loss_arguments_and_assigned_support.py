"""Module state of the losses: argument checks, an assigned support that everything derived
follows, state dicts of the wrong kind or another size, meta-device construction, and NumPy
scalars as arguments."""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest
import torch
from _helpers import backend_independent

from hlgauss_torch import (
    C51Loss,
    CategoricalHead,
    CategoricalProjection,
    HLGaussLoss,
    Support,
    TwoHotLoss,
)
from hlgauss_torch.support import SIGMA_MIN_RATIO, check_range, uniform_edges

pytestmark = pytest.mark.usefixtures("loss_backend")  # native and pure-PyTorch paths

K = 21
WIDTH = 10.0 / K  # bin width of HLGaussLoss(-5, 5, K)


def _inputs(n: int = 16, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, K, generator=g), torch.randn(n, generator=g) * 4


# ------------------------------------------------------------------------------------------
# sigma
# ------------------------------------------------------------------------------------------


@backend_independent
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"sigma": 1e-45}, "sigma"),
        ({"sigma": 1e-7 * WIDTH}, "sigma"),
        ({"sigma_ratio": 1e-9}, "sigma_ratio"),
        ({"sigma_ratio": 5e-324}, "sigma_ratio"),
    ],
)
def test_sigma_too_narrow_for_the_bins_is_refused_naming_the_argument(
    kwargs: dict[str, float], name: str
) -> None:
    with pytest.raises(ValueError, match=rf"^{name}=.* too small .* {name} >= "):
        HLGaussLoss(-5.0, 5.0, K, **kwargs)


@backend_independent
@pytest.mark.parametrize("value", [math.nan, math.inf, -1.0, 0.0])
@pytest.mark.parametrize("name", ["sigma", "sigma_ratio"])
def test_sigma_not_finite_or_not_positive_is_refused(name: str, value: float) -> None:
    with pytest.raises(ValueError, match=rf"^{name} must be a finite number > 0"):
        HLGaussLoss(-5.0, 5.0, K, **{name: value})


@backend_independent
@pytest.mark.parametrize("name", ["sigma", "sigma_ratio"])
@pytest.mark.parametrize("value", [True, "0.5", None])
def test_sigma_that_is_not_a_number_is_refused(name: str, value: object) -> None:
    if name == "sigma" and value is None:  # the default: sigma_ratio bin widths
        return
    with pytest.raises(TypeError, match=f"{name} must be a real number"):
        HLGaussLoss(-5.0, 5.0, K, **{name: value})  # type: ignore[arg-type]


@pytest.mark.parametrize("out_of_range", ["clip", "truncate"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_narrowest_accepted_sigma_gives_finite_losses_and_distributions(
    out_of_range: str, dtype: torch.dtype
) -> None:
    loss_fn = HLGaussLoss(-5.0, 5.0, K, sigma=SIGMA_MIN_RATIO * WIDTH, out_of_range=out_of_range)
    logits, target = _inputs()
    edges = loss_fn.edges
    target = torch.cat([target, edges[3:5], torch.tensor([-1e30, 1e30, -6.0, 7.0])])
    logits = torch.cat([logits, torch.randn(6, K)]).to(dtype).requires_grad_()
    out = loss_fn(logits, target.to(dtype))
    (grad,) = torch.autograd.grad(out, logits)
    probs = loss_fn.transform_to_probs(target.to(dtype))
    assert math.isfinite(out.item()) and torch.isfinite(grad).all()
    torch.testing.assert_close(probs.sum(-1), torch.ones(len(target), dtype=dtype))


@backend_independent
def test_custom_edges_check_sigma_against_the_smallest_bin() -> None:
    # non-uniform edges: sigma is in bins (their uniform space), checked against 1 bin
    edges = torch.tensor([0.0, 1e-3, 1.0, 2.0])
    HLGaussLoss(edges=edges, sigma=2e-6)
    with pytest.raises(ValueError, match=r"bins 1 wide"):
        HLGaussLoss(edges=edges, sigma=2e-7)
    HLGaussLoss(0.0, 1.0, 1000, sigma=2e-9)
    with pytest.raises(ValueError, match=r"too small for bins 0\.000999"):
        HLGaussLoss(0.0, 1.0, 1000, sigma=2e-10)


# ------------------------------------------------------------------------------------------
# the support's derived numbers follow the buffer
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["hl_gauss", "two_hot"])
def test_assigned_support_is_used_with_everything_derived(kind: str) -> None:
    # a window or uniform spacing left from the old support gave NaN on the native path
    if kind == "hl_gauss":
        loss_fn, fresh = (
            HLGaussLoss(-5.0, 5.0, K, sigma=0.3),
            HLGaussLoss(-10.0, 10.0, K, sigma=0.3),
        )
    else:
        loss_fn, fresh = TwoHotLoss(-5.0, 5.0, K), TwoHotLoss(-10.0, 10.0, K)
    logits, target = _inputs()
    loss_fn(logits, target)
    loss_fn.support = fresh.support
    torch.testing.assert_close(loss_fn(logits, target), fresh(logits, target))
    torch.testing.assert_close(loss_fn.centers, fresh.centers)
    torch.testing.assert_close(loss_fn.value_from_logits(logits), fresh.value_from_logits(logits))
    assert (loss_fn.min_value, loss_fn.max_value) == (-10.0, 10.0)
    # a non-uniform support leaves the arithmetic (uniform) lookup
    values = fresh.support.values
    values[-1] += 30.0
    custom = Support(values, fresh.support.kind)
    loss_fn.support = custom
    ref = HLGaussLoss(edges=values, sigma=0.3) if kind == "hl_gauss" else TwoHotLoss(centers=values)
    out = loss_fn(logits, target)
    assert not loss_fn.support.is_uniform and torch.isfinite(out)
    torch.testing.assert_close(out, ref(logits, target))


def test_support_of_another_number_of_bins_is_used() -> None:
    loss_fn = HLGaussLoss(-5.0, 5.0, K, sigma=0.3)
    loss_fn.support = loss_fn.support.grow(below=2, above=3)
    ref = HLGaussLoss(-5.0 - 2 * WIDTH, 5.0 + 3 * WIDTH, K + 5, sigma=0.3)
    assert loss_fn.num_bins == K + 5 and loss_fn.edges.shape == (K + 6,)
    logits, target = torch.randn(16, K + 5), torch.randn(16) * 6
    torch.testing.assert_close(loss_fn(logits, target), ref(logits, target))
    torch.testing.assert_close(loss_fn.centers, ref.centers)


@backend_independent
def test_assigned_support_keeps_the_device_and_dtype() -> None:
    loss_fn = TwoHotLoss(-5.0, 5.0, K).double().to("meta")
    loss_fn.support = Support.uniform(0.0, 1.0, 3, kind="centers")
    assert loss_fn.centers.device.type == "meta" and loss_fn.centers.dtype == torch.float64


@backend_independent
def test_support_of_the_wrong_kind_or_type_is_refused() -> None:
    loss_fn = HLGaussLoss(-5.0, 5.0, K)
    with pytest.raises(ValueError, match="HLGaussLoss needs a support of bin edges"):
        loss_fn.support = Support.uniform(-5.0, 5.0, K, kind="centers")
    with pytest.raises(ValueError, match="TwoHotLoss needs a support of bin centres"):
        TwoHotLoss(-5.0, 5.0, K).support = loss_fn.support
    with pytest.raises(TypeError, match=r"must be a hlgauss_torch\.Support"):
        loss_fn.support = torch.linspace(0.0, 1.0, 5)  # type: ignore[assignment]
    with pytest.raises(ValueError, match="too small for bins"):  # sigma stays in value units
        HLGaussLoss(-5.0, 5.0, K, sigma=1e-3).support = Support.uniform(-1e7, 1e7, K)
    assert loss_fn.num_bins == K


@backend_independent
def test_derived_centres_cannot_be_assigned_apart_from_the_edges() -> None:
    loss_fn = HLGaussLoss(-5.0, 5.0, K)
    loss_fn.centers = loss_fn.centers.clone()  # the centres the edges imply: accepted
    with pytest.raises(AttributeError, match="derived from its edges"):
        loss_fn.centers = loss_fn.centers + 1.0


def test_support_replaced_by_assignment_is_used() -> None:
    loss_fn = HLGaussLoss(-5.0, 5.0, K, sigma=0.3)
    logits, target = _inputs()
    loss_fn(logits, target)
    loss_fn.edges = uniform_edges(-10.0, 10.0, K)
    ref = HLGaussLoss(-10.0, 10.0, K, sigma=0.3)
    torch.testing.assert_close(loss_fn(logits, target), ref(logits, target))
    torch.testing.assert_close(loss_fn.transform_to_probs(target), ref.transform_to_probs(target))


@backend_independent
def test_invalid_support_assigned_through_its_buffer_raises() -> None:
    loss_fn = TwoHotLoss(-5.0, 5.0, K)
    bad = loss_fn.centers.clone()
    bad[3] = math.nan
    with pytest.raises(ValueError, match="centers must be finite"):
        loss_fn.centers = bad
    assert torch.isfinite(loss_fn.centers).all()


@backend_independent
def test_device_moves_and_casts_keep_the_support_without_reading_values() -> None:
    loss_fn = HLGaussLoss(-5.0, 5.0, K)
    on_meta = copy.deepcopy(loss_fn).to("meta")  # no values to read: the support carries
    assert on_meta.support == loss_fn.support and on_meta.support.is_uniform
    wide = copy.deepcopy(loss_fn).double()
    assert wide.support == loss_fn.support and wide.edges.dtype == torch.float64


# ------------------------------------------------------------------------------------------
# state dicts
# ------------------------------------------------------------------------------------------


@backend_independent
def test_two_hot_state_dict_into_hl_gauss_names_the_mismatch() -> None:
    with pytest.raises(RuntimeError, match=r'Missing key\(s\) in state_dict: "edges"'):
        HLGaussLoss(-5.0, 5.0, K).load_state_dict(TwoHotLoss(-5.0, 5.0, K + 1).state_dict())
    with pytest.raises(RuntimeError, match=r'Unexpected key\(s\) in state_dict: .*"edges"'):
        TwoHotLoss(-5.0, 5.0, K + 1).load_state_dict(HLGaussLoss(-5.0, 5.0, K).state_dict())


def test_state_dict_with_another_number_of_bins_rebuilds_the_support() -> None:
    saved = HLGaussLoss(0.0, 100.0, K + 4, sigma=9.0)
    fresh = HLGaussLoss(-5.0, 5.0, K)
    fresh.load_state_dict(saved.state_dict())
    assert fresh.support == saved.support and fresh.sigma == 9.0
    logits, target = torch.randn(8, K + 4), torch.rand(8) * 120
    torch.testing.assert_close(fresh(logits, target), saved(logits, target), rtol=0, atol=0)
    head = CategoricalHead(3, Support.uniform(0.0, 1.0, 5, kind="centers"))
    head.load_state_dict(CategoricalHead(3, torch.linspace(-1.0, 1.0, 5)).state_dict())
    torch.testing.assert_close(head.support.centers, torch.linspace(-1.0, 1.0, 5))


@backend_independent
def test_state_dict_with_an_invalid_support_is_refused() -> None:
    state = TwoHotLoss(-5.0, 5.0, K).state_dict()
    state["centers"] = state["centers"].flip(0)
    loss_fn = TwoHotLoss(-5.0, 5.0, K)
    with pytest.raises(RuntimeError, match=r"cannot load centers into TwoHotLoss: .*increasing"):
        loss_fn.load_state_dict(state)
    assert loss_fn.support == TwoHotLoss(-5.0, 5.0, K).support


def test_non_strict_load_without_extra_state_keeps_sigma() -> None:
    saved = HLGaussLoss(0.0, 100.0, K, sigma=9.0).state_dict()
    del saved["_extra_state"]
    fresh = HLGaussLoss(-5.0, 5.0, K, sigma=0.3)
    fresh.load_state_dict(saved, strict=False)
    # sigma is kept in value units; everything derived from the support follows the new one
    ref = HLGaussLoss(0.0, 100.0, K, sigma=0.3)
    assert fresh.sigma == 0.3 and fresh.support == ref.support
    logits, target = _inputs()
    torch.testing.assert_close(fresh(logits, target * 20), ref(logits, target * 20))
    with pytest.raises(RuntimeError, match="_extra_state"):
        HLGaussLoss(-5.0, 5.0, K).load_state_dict(saved)  # strict: refused, as PyTorch does
    # a loss without extra state reports only its buffers
    result = C51Loss(0.0, 1.0, K).load_state_dict({}, strict=False)
    assert result.missing_keys == ["centers"]


# ------------------------------------------------------------------------------------------
# meta device
# ------------------------------------------------------------------------------------------


def test_losses_build_under_the_meta_device_and_load_afterwards() -> None:
    with torch.device("meta"):
        losses = [
            HLGaussLoss(-5.0, 5.0, K),
            HLGaussLoss(edges=[0.0, 1.0, 3.0]),
            TwoHotLoss(-5.0, 5.0, K),
            C51Loss(-5.0, 5.0, K),
            CategoricalProjection(-5.0, 5.0, K),
        ]
    for loss_fn in losses:
        assert all(b.device.type == "meta" for b in loss_fn.buffers()), loss_fn
        repr(loss_fn)
    meta = losses[0]
    meta.to_empty(device="cpu")
    ref = HLGaussLoss(-5.0, 5.0, K)
    meta.load_state_dict(ref.state_dict())
    logits, target = _inputs()
    torch.testing.assert_close(meta(logits, target), ref(logits, target), rtol=0, atol=0)


# ------------------------------------------------------------------------------------------
# NumPy scalars
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("int_type", [np.int64, np.int32, np.uint8])
@pytest.mark.parametrize("float_type", [np.float32, np.float64, np.int64])
def test_numpy_scalars_are_accepted_as_numbers(int_type: type, float_type: type) -> None:
    lo, hi, k = float_type(-5), float_type(5), int_type(K)
    check_range(lo, hi, k)
    ref = HLGaussLoss(-5.0, 5.0, K, sigma=0.5)
    loss_fn = HLGaussLoss(lo, hi, k, sigma=np.float32(0.5))
    logits, target = _inputs()
    torch.testing.assert_close(loss_fn(logits, target), ref(logits, target))
    HLGaussLoss(lo, hi, k, sigma_ratio=np.float32(0.75))
    for cls in (TwoHotLoss, C51Loss, CategoricalProjection):
        assert cls(lo, hi, k).num_bins == K


@backend_independent
@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"num_bins": np.float64(21.0)}, "num_bins must be an integer"),
        ({"num_bins": True}, "num_bins must be an integer"),
        ({"min_value": np.bool_(False)}, "min_value must be a real number"),
        ({"max_value": "5"}, "max_value must be a real number"),
    ],
)
def test_non_numbers_and_bools_are_still_refused(kwargs: dict[str, object], error: str) -> None:
    args: dict[str, object] = {"min_value": -5.0, "max_value": 5.0, "num_bins": K, **kwargs}
    with pytest.raises(TypeError, match=error):
        TwoHotLoss(**args)  # type: ignore[arg-type]


@backend_independent
@pytest.mark.parametrize(
    "make",
    [lambda: HLGaussLoss(0, 1, 11), lambda: TwoHotLoss(0, 1, 11), lambda: C51Loss(0, 1, 11)],
    ids=["hl_gauss", "two_hot", "c51"],
)
def test_reduction_assigned_after_construction_is_checked(make: Any) -> None:
    loss = make()
    loss.reduction = "sum"
    assert loss.reduction == "sum"
    with pytest.raises(ValueError, match="reduction"):
        loss.reduction = "summ"
    assert loss.reduction == "sum"  # the bad value was not kept
