"""Constructor validation of the losses and the projection, and the support helpers."""

from __future__ import annotations

import math

import pytest
import torch

from hlgauss_torch import (
    C51Loss,
    CategoricalProjection,
    HLGaussLoss,
    TwoHotLoss,
    padded_range,
    return_range,
)
from hlgauss_torch.support import bin_centers, uniform_centers, uniform_edges, validate_support

ALL = [HLGaussLoss, TwoHotLoss, C51Loss, CategoricalProjection]


@pytest.mark.parametrize("cls", ALL)
@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((1.0, 1.0, 10), "min_value must be < max_value"),
        ((2.0, 1.0, 10), "min_value must be < max_value"),
        ((-math.inf, 1.0, 10), "min_value must be finite"),
        ((0.0, math.inf, 10), "max_value must be finite"),
        ((math.nan, 1.0, 10), "finite"),
        ((0.0, 1.0, 1), "num_bins must be an integer >= 2"),
        ((0.0, 1.0, 0), "num_bins must be an integer >= 2"),
        ((0.0, 1.0, -3), ">= 2"),
    ],
)
def test_constructor_validation(cls, args, match) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=match):
        cls(*args)


@pytest.mark.parametrize("cls", ALL)
def test_constructor_type_and_argument_errors(cls) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(TypeError, match="num_bins"):
        cls(0.0, 1.0, 10.0)
    with pytest.raises(ValueError, match="required"):
        cls(0.0, 1.0)
    with pytest.raises(ValueError, match="not both"):
        bins = "edges" if cls is HLGaussLoss else "centers"
        cls(0.0, 1.0, 3, **{bins: [0.0, 0.5, 1.0, 2.0]})
    with pytest.raises(ValueError, match="too narrow"):
        cls(8192.0, 8192.001, 3)  # float32 cannot hold distinct values there


@pytest.mark.parametrize("sigma", [0.0, -1.0, math.nan, math.inf])
def test_sigma_validation(sigma: float) -> None:
    with pytest.raises(ValueError, match="sigma must be a finite number > 0"):
        HLGaussLoss(0.0, 1.0, 10, sigma=sigma)
    with pytest.raises(ValueError, match="sigma_ratio must be a finite number > 0"):
        HLGaussLoss(0.0, 1.0, 10, sigma_ratio=sigma)


def test_reduction_validation() -> None:
    for cls in (HLGaussLoss, TwoHotLoss, C51Loss):
        with pytest.raises(ValueError, match="reduction must be one of"):
            cls(0.0, 1.0, 10, reduction="avg")


@pytest.mark.parametrize(
    ("support", "match"),
    [
        ([0.0, 1.0, 1.0, 2.0], "strictly increasing"),
        ([0.0, 2.0, 1.0], "strictly increasing"),
        ([0.0, math.nan, 1.0], "finite"),
        ([0.0, 1.0, math.inf], "finite"),
        ([[0.0, 1.0, 2.0]], "1-D"),
        ([0.0, 1.0], "at least 3"),
    ],
)
def test_custom_support_validation(support, match) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=match):
        HLGaussLoss(edges=support)
    with pytest.raises(ValueError, match=match):
        validate_support(support)


def test_custom_support_is_copied() -> None:
    edges = torch.tensor([0.0, 1.0, 3.0, 6.0])
    loss = HLGaussLoss(edges=edges)
    edges[0] = -100.0
    assert loss.edges[0] == 0.0
    assert loss.sigma == pytest.approx(0.75)  # in bins: custom edges' uniform space
    torch.testing.assert_close(loss.centers, torch.tensor([0.5, 2.0, 4.5]))


def test_uniform_geometry() -> None:
    torch.testing.assert_close(uniform_edges(0.0, 1.0, 4), torch.tensor([0, 0.25, 0.5, 0.75, 1]))
    torch.testing.assert_close(uniform_centers(-1.0, 1.0, 3), torch.tensor([-1.0, 0.0, 1.0]))
    torch.testing.assert_close(bin_centers(torch.tensor([0.0, 1.0, 3.0])), torch.tensor([0.5, 2.0]))
    # built in float64 and rounded once: ends exact
    e = uniform_edges(-64.7, 483.3, 115)
    assert e[0].item() == torch.tensor(-64.7).item() and e[-1].item() == torch.tensor(483.3).item()
    assert TwoHotLoss(-10.0, 10.0, 51).num_bins == 51
    assert HLGaussLoss(-10.0, 10.0, 51).edges.numel() == 52
    loss = HLGaussLoss(-10.0, 10.0, 51)
    assert (loss.min_value, loss.max_value) == (-10.0, 10.0)


def test_return_range() -> None:
    assert return_range(0.0, 1.0, 0.99) == (0.0, pytest.approx(100.0))
    lo, hi = return_range(-1.0, 1.0, 0.9, horizon=10)
    s = sum(0.9**t for t in range(10))
    assert (lo, hi) == (pytest.approx(-s), pytest.approx(s))
    assert return_range(1.0, 2.0, 1.0, horizon=5) == (0.0, 10.0)  # contains 0: episodes end
    assert return_range(-2.0, -1.0, 0.5) == (-4.0, 0.0)
    for args, kwargs, match in [
        ((1.0, 0.0, 0.9), {}, "reward_min"),
        ((0.0, 1.0, 1.5), {}, "gamma"),
        ((0.0, 1.0, 1.0), {}, "horizon"),
        ((0.0, 1.0, 0.9), {"horizon": 0}, "horizon"),
        ((0.0, 0.0, 0.9), {}, "single point"),
    ]:
        with pytest.raises(ValueError, match=match):
            return_range(*args, **kwargs)


def test_padded_range() -> None:
    lo, hi = padded_range(-10.0, 10.0, 51)
    width = (hi - lo) / 51
    assert -10.0 - lo == pytest.approx(5 * 0.75 * width, rel=1e-6)
    assert hi - 10.0 == pytest.approx(5 * 0.75 * width, rel=1e-6)
    assert padded_range(0.0, 1.0, 10, n_sigma=0.0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="too small"):
        padded_range(0.0, 1.0, 7, sigma_ratio=0.75, n_sigma=5.0)
    with pytest.raises(ValueError):
        padded_range(0.0, 1.0, 10, sigma_ratio=0.0)


def test_two_atom_custom_support_is_allowed_for_atoms_only() -> None:
    # Two atoms are a valid Two-Hot / C51 support (as num_bins=2 is); two edges are one bin.
    loss = TwoHotLoss(centers=[0.0, 1.0])
    p = loss.transform_to_probs(torch.tensor([0.25]))
    torch.testing.assert_close(p, torch.tensor([[0.75, 0.25]]))
    assert CategoricalProjection(centers=[0.0, 1.0]).num_bins == 2
    with pytest.raises(ValueError, match="at least 3"):
        HLGaussLoss(edges=[0.0, 1.0])
