"""Comparisons with existing implementations, in their valid range, and regression tests for
where they break: the paper's Appendix A listing and hl-gauss-pytorch at equal sigma."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as TF
from _reference import cross_entropy_ref, hl_gauss_ref

from hlgauss_torch import HLGaussLoss

LO, HI, K = -10.0, 10.0, 51
SIGMA = 0.75 * (HI - LO) / K


class PaperHLGaussLoss(nn.Module):
    """The PyTorch listing of the paper's Appendix A, re-typed verbatim."""

    def __init__(self, min_value: float, max_value: float, num_bins: int, sigma: float):
        super().__init__()
        self.min_value = min_value
        self.max_value = max_value
        self.num_bins = num_bins
        self.sigma = sigma
        self.support = torch.linspace(min_value, max_value, num_bins + 1, dtype=torch.float32)

    def forward(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return TF.cross_entropy(logits, self.transform_to_probs(target))

    def transform_to_probs(self, target: torch.Tensor) -> torch.Tensor:
        cdf_evals = torch.special.erf(
            (self.support - target.unsqueeze(-1)) / (torch.sqrt(torch.tensor(2.0)) * self.sigma)
        )
        z = cdf_evals[..., -1] - cdf_evals[..., 0]
        bin_probs = cdf_evals[..., 1:] - cdf_evals[..., :-1]
        return bin_probs / z.unsqueeze(-1)

    def transform_from_probs(self, probs: torch.Tensor) -> torch.Tensor:
        centers = (self.support[:-1] + self.support[1:]) / 2
        return torch.sum(probs * centers, dim=-1)


@pytest.fixture
def paper() -> PaperHLGaussLoss:
    return PaperHLGaussLoss(LO, HI, K, SIGMA)


# ------------------------------------------------------------------------------------------
# agreement with the listing in its valid range
# ------------------------------------------------------------------------------------------


def test_same_support_and_centres(paper: PaperHLGaussLoss) -> None:
    ours = HLGaussLoss(LO, HI, K)
    torch.testing.assert_close(ours.edges, paper.support, rtol=0, atol=1e-6)
    assert ours.sigma == pytest.approx(SIGMA)
    p = torch.softmax(torch.randn(7, K), -1)
    torch.testing.assert_close(ours.transform_from_probs(p), paper.transform_from_probs(p))


def test_matches_listing_inside_the_support(paper: PaperHLGaussLoss) -> None:
    y = torch.linspace(LO, HI, 1001)
    for mode in ("clip", "truncate"):
        ours = HLGaussLoss(LO, HI, K, out_of_range=mode)
        torch.testing.assert_close(
            ours.transform_to_probs(y), paper.transform_to_probs(y), rtol=0, atol=2e-6
        )
    torch.manual_seed(0)
    logits = torch.randn(1001, K) * 2
    torch.testing.assert_close(HLGaussLoss(LO, HI, K)(logits, y), paper(logits, y))


def test_truncate_matches_listing_a_few_sigma_outside(paper: PaperHLGaussLoss) -> None:
    # the listing is the truncated Gaussian; it is still accurate 2 sigma out
    ours = HLGaussLoss(LO, HI, K, out_of_range="truncate")
    y = torch.tensor([HI + 0.5 * SIGMA, HI + 2 * SIGMA, LO - SIGMA, LO - 2 * SIGMA])
    torch.testing.assert_close(
        ours.transform_to_probs(y), paper.transform_to_probs(y), rtol=0, atol=1e-5
    )


# ------------------------------------------------------------------------------------------
# regressions: where the listing breaks
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_sigma", [6.0, 9.0, 1e4])
def test_regression_listing_nan_six_sigma_out(paper: PaperHLGaussLoss, n_sigma: float) -> None:
    y = torch.tensor([HI + n_sigma * SIGMA, LO - n_sigma * SIGMA])
    assert torch.isnan(paper.transform_to_probs(y)).all()  # 0 / 0
    logits = torch.randn(2, K, requires_grad=True)
    for mode in ("clip", "truncate"):
        ours = HLGaussLoss(LO, HI, K, out_of_range=mode)
        p = ours.transform_to_probs(y)
        assert torch.isfinite(p).all() and ((p.sum(-1) - 1).abs() <= 1e-6).all()
        loss = ours(logits, y)
        (g,) = torch.autograd.grad(loss, logits)
        assert torch.isfinite(loss) and torch.isfinite(g).all() and g.abs().sum() > 0


def test_regression_listing_uses_dim_1_as_classes(paper: PaperHLGaussLoss) -> None:
    torch.manual_seed(1)
    b, t = 4, 3
    logits = torch.randn(b, t, K) * 2
    y = torch.randn(b, t) * 3
    edges = paper.support.tolist()
    p = np.stack([hl_gauss_ref(v, edges, SIGMA) for v in y.reshape(-1).tolist()])
    ref = cross_entropy_ref(logits.reshape(-1, K).numpy(), p).mean()
    # F.cross_entropy takes dim 1 (T) as the classes: no error, a wrong number
    listing = paper(logits, y).item()
    assert abs(listing - ref) > 0.1  # silently wrong
    ours = HLGaussLoss(LO, HI, K)(logits, y).item()
    assert ours == pytest.approx(ref, rel=1e-5)


def test_regression_listing_b1k_is_exactly_zero(paper: PaperHLGaussLoss) -> None:
    torch.manual_seed(2)
    logits = torch.randn(5, 1, K) * 2
    y = torch.randn(5, 1) * 3
    assert paper(logits, y).item() == 0.0  # softmax over a dimension of size 1
    edges = paper.support.tolist()
    p = np.stack([hl_gauss_ref(v, edges, SIGMA) for v in y.reshape(-1).tolist()])
    ref = cross_entropy_ref(logits.reshape(-1, K).numpy(), p).mean()
    ours = HLGaussLoss(LO, HI, K)(logits, y)
    assert ours.item() > 1.0 and ours.item() == pytest.approx(ref, rel=1e-5)


# ------------------------------------------------------------------------------------------
# hl-gauss-pytorch (optional test dependency) at equal sigma
# ------------------------------------------------------------------------------------------


def _lucidrains():  # type: ignore[no-untyped-def]
    hgp = pytest.importorskip("hl_gauss_pytorch")
    # its sigma is in value units like ours; its support is linspace(min, max, num_bins + 1)
    # like ours; it renormalises over the support (no clipping by default): the truncated
    # Gaussian, our out_of_range="truncate". Its default sigma is 2 bins, so pass ours.
    return hgp.HLGaussLoss(LO, HI, K, sigma=SIGMA, warn_out_of_range=False)


def test_hl_gauss_pytorch_matches_inside_the_support() -> None:
    theirs = _lucidrains()
    torch.testing.assert_close(theirs.support, HLGaussLoss(LO, HI, K).edges, rtol=0, atol=1e-6)
    y = torch.linspace(LO, HI, 1001)
    for mode in ("clip", "truncate"):
        ours = HLGaussLoss(LO, HI, K, out_of_range=mode)
        torch.testing.assert_close(
            ours.transform_to_probs(y), theirs.transform_to_probs(y), rtol=0, atol=2e-6
        )
    torch.manual_seed(3)
    logits = torch.randn(1001, K)
    torch.testing.assert_close(HLGaussLoss(LO, HI, K)(logits, y), theirs(logits, y))
    p = torch.softmax(logits, -1)
    torch.testing.assert_close(
        HLGaussLoss(LO, HI, K).transform_from_probs(p), theirs.transform_from_probs(p)
    )


def test_hl_gauss_pytorch_truncated_matches_a_few_sigma_out() -> None:
    theirs = _lucidrains()
    ours = HLGaussLoss(LO, HI, K, out_of_range="truncate")
    y = torch.tensor([HI + SIGMA, HI + 3 * SIGMA, LO - 4 * SIGMA])
    torch.testing.assert_close(
        ours.transform_to_probs(y), theirs.transform_to_probs(y), rtol=0, atol=2e-6
    )


def test_regression_hl_gauss_pytorch_subnormalised_far_out() -> None:
    theirs = _lucidrains()
    y = torch.tensor([HI + 10 * SIGMA, LO - 10 * SIGMA])
    assert (theirs.transform_to_probs(y).sum(-1) < 0.5).all()  # silently not a distribution
    logits = torch.randn(2, K, requires_grad=True)
    (g_theirs,) = torch.autograd.grad(theirs(logits, y), logits)
    assert g_theirs.abs().max().item() < 1e-6  # the loss no longer trains
    for mode in ("clip", "truncate"):
        ours = HLGaussLoss(LO, HI, K, out_of_range=mode)
        assert ((ours.transform_to_probs(y).sum(-1) - 1).abs() <= 1e-6).all()
        (g,) = torch.autograd.grad(ours(logits, y), logits)
        assert g.abs().max().item() > 1e-3
