"""The support value: built and validated once, grown exactly, held by every loss and head."""

from __future__ import annotations

import math

import pytest
import torch

from hlgauss_torch import (
    C51Loss,
    CategoricalHead,
    CategoricalProjection,
    HLGaussLoss,
    Support,
    TwoHotLoss,
    transformed_edges,
)
from hlgauss_torch import functional as F
from hlgauss_torch.transforms import SymlogTransform


def test_uniform_edges_and_centres_are_the_papers() -> None:
    s = Support.uniform(-10.0, 10.0, 51)
    torch.testing.assert_close(s.edges, torch.linspace(-10.0, 10.0, 52), rtol=0, atol=2e-6)
    assert s.edges is not None and s.centers.shape == (51,) and s.widths.shape == (51,)
    torch.testing.assert_close(s.centers, (s.edges[1:] + s.edges[:-1]) / 2)
    assert (s.kind, s.num_bins, s.min_value, s.max_value) == ("edges", 51, -10.0, 10.0)
    assert s.is_uniform and s.spacing == pytest.approx(20 / 51)
    assert s.mean_width == pytest.approx(20 / 51) and s.min_width == pytest.approx(20 / 51, 1e-5)
    atoms = Support.uniform(-10.0, 10.0, 51, kind="centers")
    assert atoms.edges is None and atoms.kind == "centers" and atoms.widths.shape == (50,)
    torch.testing.assert_close(atoms.centers, torch.linspace(-10.0, 10.0, 51))


def test_the_losses_hold_the_support_their_arguments_describe() -> None:
    assert HLGaussLoss(-1.0, 1.0, 8).support == Support.uniform(-1.0, 1.0, 8)
    for cls in (TwoHotLoss, C51Loss, CategoricalProjection):
        assert cls(-1.0, 1.0, 8).support == Support.uniform(-1.0, 1.0, 8, kind="centers")
    edges = transformed_edges(-100.0, 100.0, 10, SymlogTransform())
    custom = HLGaussLoss(edges=edges).support
    assert custom == Support.from_edges(edges) and not custom.is_uniform and custom.spacing is None
    assert CategoricalHead.for_loss(3, HLGaussLoss(edges=edges)).support == custom


@pytest.mark.parametrize("kind", ["edges", "centers"])
def test_grow_appends_bins_of_the_same_width_and_keeps_the_old_ones(kind: str) -> None:
    s = Support.uniform(-1.0, 3.0, 8, kind=kind)  # type: ignore[arg-type]
    grown = s.grow(below=2, above=5)
    assert grown.num_bins == 15 and grown.is_uniform and grown.kind == kind
    assert torch.equal(grown.values[2:-5], s.values)  # the old bins' values, bit for bit
    assert torch.equal(grown.centers[2:-5], s.centers)
    w = s.spacing
    assert w is not None and grown.spacing == pytest.approx(w, rel=1e-6)
    assert grown.min_value == pytest.approx(s.min_value - 2 * w)
    assert grown.max_value == pytest.approx(s.max_value + 5 * w)
    assert s.grow() is s and s.grow(above=1).grow(below=1) == s.grow(below=1, above=1)
    assert s.num_bins == 8  # immutable: growing built a new support


def test_grow_refuses_negative_counts_and_non_uniform_supports() -> None:
    s = Support.uniform(0.0, 1.0, 4)
    with pytest.raises(ValueError, match="below must be >= 0"):
        s.grow(below=-1)
    with pytest.raises(TypeError, match="above must be an integer"):
        s.grow(above=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"non-uniform support .* Support\.from_edges"):
        Support.from_edges([0.0, 1.0, 3.0]).grow(above=1)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: Support.from_edges([0.0, 1.0]), "at least 3"),
        (lambda: Support.from_centers([0.0]), "at least 2"),
        (lambda: Support.from_edges([0.0, 2.0, 1.0]), "strictly increasing"),
        (lambda: Support.from_centers([0.0, math.nan]), "finite"),
        (lambda: Support.uniform(1.0, 0.0, 4), "min_value must be < max_value"),
        (lambda: Support.uniform(1.0, 1.0 + 1e-6, 40), "too narrow"),
        (lambda: Support([0.0, 1.0], "bins"), "kind must be"),  # type: ignore[arg-type]
    ],
)
def test_bad_supports_are_refused_once_at_construction(make, match: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=match):
        make()


def test_support_tensors_are_copies_on_the_cpu() -> None:
    s = Support.from_edges(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64))
    assert s.dtype == torch.float64 and s.edges is not None and s.edges.device.type == "cpu"
    s.centers.add_(1.0)  # editing a copy changes nothing
    torch.testing.assert_close(s.centers, torch.tensor([0.5, 1.5], dtype=torch.float64))
    assert Support.from_centers(torch.tensor([0, 1, 2])).dtype == torch.float32
    assert hash(s) == hash(Support.from_edges(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)))
    assert "uniform" in repr(s)


def test_sigma_is_keyword_only_as_python_refuses_any_other() -> None:
    with pytest.raises(TypeError, match="positional argument"):
        HLGaussLoss(0.0, 1.0, 51, 0.1)  # type: ignore[misc]
    with pytest.raises(TypeError, match="positional argument"):
        TwoHotLoss(0.0, 1.0, 51, "sum")  # type: ignore[misc]
    with pytest.raises(TypeError, match="positional argument"):
        CategoricalHead(3, [0.0, 1.0], 2)  # type: ignore[misc]


def test_removed_spellings_fail_as_python_fails() -> None:
    loss = HLGaussLoss(0.0, 1.0, 4)
    for name in ("value", "probs"):
        with pytest.raises(AttributeError):
            getattr(CategoricalHead(3, loss.centers), name)
    with pytest.raises(AttributeError):
        loss.value  # noqa: B018
    with pytest.raises(TypeError, match="unexpected keyword argument 'locations'"):
        F.two_hot_probs(torch.zeros(2), locations=torch.linspace(0, 1, 3))  # type: ignore[call-arg]
    import hlgauss_torch.support as support_module

    assert not hasattr(support_module, "uniform_locations")


def test_one_readout_for_losses_and_heads() -> None:
    loss = HLGaussLoss(-2.0, 2.0, 9)
    head = CategoricalHead.for_loss(3, loss, n_outputs=2)
    logits = head(torch.randn(5, 3))
    expected = F.value_from_logits(logits, loss.centers)
    assert expected.shape == (5, 2)
    torch.testing.assert_close(head.value_from_logits(logits), expected, rtol=0, atol=0)
    torch.testing.assert_close(loss.value_from_logits(logits), expected, rtol=0, atol=0)
    probs = F.probs_from_logits(logits.to(torch.bfloat16), num_bins=9)
    assert probs.dtype == torch.float32  # one dtype rule: at least float32
    torch.testing.assert_close(loss.probs_from_logits(logits), head.probs_from_logits(logits))
    with pytest.raises(ValueError, match="support has 9 bins"):
        F.probs_from_logits(torch.zeros(2, 8), num_bins=9)


def test_head_support_assignment_replaces_only_the_centres() -> None:
    head = CategoricalHead(3, torch.linspace(0.0, 1.0, 5), n_outputs=2)
    weight = head.linear.weight.detach().clone()
    head.support = head.support.grow(above=2)
    assert head.num_bins == 7 and head.centers.shape == (7,)
    assert torch.equal(head.linear.weight, weight)  # the rows are the caller's to grow
    with pytest.raises(TypeError, match=r"must be a hlgauss_torch\.Support"):
        head.support = [0.0, 1.0]  # type: ignore[assignment]
