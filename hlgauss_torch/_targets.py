"""Target distributions in PyTorch ops: HL-Gauss bin masses, their windows, the Two-Hot pair.

The maths behind :func:`hlgauss_torch.functional.hl_gauss_probs` and
:func:`~hlgauss_torch.functional.two_hot_probs`, shared with the losses' pure-PyTorch path
(:mod:`hlgauss_torch._cross_entropy`), which needs only a window of bins around each target.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._validation import check_support_device, compute_dtype
from ._validation import min_width as edges_min_width

INV_SQRT2 = 1.0 / math.sqrt(2.0)


def gauss_bin_masses(x: Tensor) -> Tensor:
    """Gaussian mass of each bin from standardised edges ``x (..., M + 1)``; ``(..., M)``.

    Each bin is integrated from the side away from the mean, with ``erfc``, so tail masses keep
    their relative precision instead of cancelling (``erf(b) - erf(a)`` loses it from about
    4 sigma and underflows to 0 at about 6 sigma in float32).
    """
    tail = torch.special.erfc(x.abs() * INV_SQRT2).mul_(0.5)  # P(Z > |x|)
    a, b = x[..., :-1], x[..., 1:]
    ta, tb = tail[..., :-1], tail[..., 1:]
    above = ta - tb  # bin entirely above the mean (a >= 0)
    below = tb - ta  # bin entirely below the mean (b <= 0)
    inside = 1.0 - ta - tb  # the bin that holds the mean
    mass = torch.where(a >= 0, above, torch.where(b <= 0, below, inside))
    return mass.clamp_min_(0.0)


def _log1mexp(u: Tensor) -> Tensor:
    """``log(1 - exp(u))`` for ``u <= 0``, accurate on both sides of ``-log 2``."""
    return torch.where(u > -math.log(2.0), torch.log(-torch.expm1(u)), torch.log1p(-torch.exp(u)))


def gauss_bin_log_masses(x: Tensor) -> Tensor:
    """Log of :func:`gauss_bin_masses`, finite wherever a bin's mass is representable."""
    log_tail = torch.special.log_ndtr(-x.abs())
    a, b = x[..., :-1], x[..., 1:]
    la, lb = log_tail[..., :-1], log_tail[..., 1:]
    up = a >= 0
    near = torch.where(up, la, lb)
    far = torch.where(up, lb, la)
    same_side = up | (b <= 0)
    diff = (far - near).clamp_max(0.0)
    one_side = near + _log1mexp(diff)
    straddle = torch.log1p(-(la.exp() + lb.exp()))
    return torch.where(same_side, one_side, straddle)


def truncation_bound(sigma: float, min_width: float, dtype: torch.dtype) -> float:
    # Beyond this distance outside the support, a truncated Gaussian's mass on the support is
    # one-hot on the end bin to the compute dtype's resolution (adjacent-bin ratio below the
    # smallest subnormal), so clamping the target there changes nothing representable.
    log_tiny = 745.0 if dtype == torch.float64 else 104.0
    return (log_tiny * sigma / min_width + 1.0) * sigma


def hl_gauss_prepare(
    target: Tensor,
    edges: Tensor,
    sigma: float,
    out_of_range: str,
    min_width: float,
) -> Tensor:
    lo, hi = edges[0], edges[-1]
    if out_of_range == "clip":
        return torch.clamp(target, lo, hi)
    bound = truncation_bound(sigma, min_width, target.dtype)
    return torch.clamp(target, lo - bound, hi + bound)


def bin_index(y: Tensor, edges: Tensor) -> Tensor:
    """Index of the bin holding each (clipped) ``y`` in ``[0, K - 1]``; NaN maps to 0."""
    y = torch.nan_to_num(y, nan=0.0).contiguous()
    return torch.bucketize(y, edges[1:-1].contiguous(), right=True)


def hl_gauss_weights(x: Tensor, out_of_range: str) -> Tensor:
    if out_of_range == "clip":
        mass = gauss_bin_masses(x)
        return mass / mass.sum(-1, keepdim=True)
    return torch.softmax(gauss_bin_log_masses(x), dim=-1)


def hl_gauss_window_accurate(
    y: Tensor, edges: Tensor, sigma: float, window: int, out_of_range: str, min_width: float
) -> tuple[Tensor | None, Tensor]:
    """Window (``start (N,)``, ``probs (N, window)``) with tail-accurate masses (any edges).

    The erfc orientation (clip) or log space (truncate) of :func:`hl_gauss_probs`, restricted to
    ``window`` bins; ``start`` is ``None`` when ``window >= K`` (dense).
    """
    num_bins = edges.numel() - 1
    e = edges.to(y.dtype)
    y = hl_gauss_prepare(y, e, sigma, out_of_range, min_width)
    if window >= num_bins:
        return None, hl_gauss_weights((e - y.unsqueeze(-1)) / sigma, out_of_range)
    start = (bin_index(y, e) - window // 2).clamp(0, num_bins - window)
    cols = start.unsqueeze(-1) + torch.arange(window + 1, device=y.device)
    return start, hl_gauss_weights((e[cols] - y.unsqueeze(-1)) / sigma, out_of_range)


def hl_gauss_window_fast(
    y: Tensor,
    edges: Tensor,
    sigma: float,
    window: int,
    uniform: tuple[float, float] | None,
) -> tuple[Tensor | None, Tensor]:
    """The clipped loss's target: ``erf`` differences in a window (or dense), few ops.

    With the target clipped into the support, at least about half the Gaussian's mass lies in
    the window, so the normaliser never underflows and each bin mass is exact to float32
    resolution in absolute terms, which is all the loss and its gradient see. (The relative
    precision of far-tail masses, kept by :func:`hl_gauss_probs`, does not matter here.)
    Uniform supports (``uniform = (e_0, w)``) clamp with Python numbers and find the window's
    first bin arithmetically instead of by binary search.
    """
    num_bins = edges.numel() - 1
    c = INV_SQRT2 / sigma
    e = edges.to(y.dtype)
    if uniform is not None:
        lo, width = uniform
        y = torch.clamp(y, lo, lo + num_bins * width)
    else:
        y = torch.clamp(y, e[0], e[-1])
    # Standardised edges are always (e_j - y) * c from the stored edges: e_j - y is exact for
    # edges near y, where the mass is (an arithmetic e_0 + j w would lose ~K ulps there).
    if window >= num_bins:
        x = torch.sub(e, y.unsqueeze(-1)).mul_(c)
        start = None
    else:
        half = window // 2
        y_idx = torch.nan_to_num(y, nan=0.0)
        if uniform is not None:
            lo, width = uniform
            pos = torch.sub(y_idx, lo).mul_(1.0 / width).floor_().sub_(half)
            start = pos.clamp_(0, num_bins - window).long()
        else:
            start = (bin_index(y_idx, e) - half).clamp(0, num_bins - window)
        # the window's edges as contiguous runs of the edge vector (no (N, k) index tensor)
        win_edges = e.unfold(0, window + 1, 1).index_select(0, start)
        x = win_edges.sub_(y.unsqueeze(-1)).mul_(c)
    x.erf_()
    p = torch.diff(x, dim=-1)
    return start, p.div_(p.sum(-1, keepdim=True))


def two_hot_pair(target: Tensor, centers: Tensor) -> tuple[Tensor, Tensor]:
    """Indices ``(*batch, 2)`` and weights ``(*batch, 2)`` of the Two-Hot distribution.

    The pair is found by binary search (one op, exact at atoms, for uniform atoms too) and
    split by the atoms themselves, so ``p_lo z_lo + p_hi z_hi = y`` up to rounding.
    """
    dtype = compute_dtype(target.dtype)
    z = centers.to(dtype)
    k = z.numel()
    y = torch.clamp(target.detach().to(dtype), z[0], z[-1])
    y_idx = torch.nan_to_num(y, nan=0.0).contiguous()
    lower = (torch.bucketize(y_idx, z, right=True) - 1).clamp(0, k - 2)
    z_lo, z_hi = z[lower], z[lower + 1]
    frac = ((y - z_lo) / (z_hi - z_lo)).clamp(0.0, 1.0)
    index = torch.stack((lower, lower + 1), dim=-1)
    weights = torch.stack((1.0 - frac, frac), dim=-1)
    return index, weights


def hl_gauss_dense(
    target: Tensor, edges: Tensor, sigma: float, out_of_range: str, min_width: float | None
) -> Tensor:
    """:func:`hlgauss_torch.functional.hl_gauss_probs` with the narrowest bin's width.

    ``min_width`` (used by ``"truncate"``) is computed from ``edges`` when None, which costs a
    device sync; the modules pass their support's.
    """
    check_support_device(target, edges, "edges", "target")
    dtype = compute_dtype(target.dtype)
    if min_width is None:
        min_width = edges_min_width(edges) if out_of_range == "truncate" else 1.0
    e = edges.to(dtype)
    y = hl_gauss_prepare(target.detach().to(dtype), e, sigma, out_of_range, min_width)
    return hl_gauss_weights((e - y.unsqueeze(-1)) / sigma, out_of_range)


def atom_projection(q: Tensor, r: Tensor, g: Tensor, d: Tensor, centers: Tensor) -> Tensor:
    """C51's projection in PyTorch ops (see ``functional.categorical_projection``).

    Vectorised with two ``scatter_add`` calls along the atom dimension: indices stay inside
    each row, and mass is conserved when ``Tz`` lands exactly on an atom, at both clamped ends
    and for terminal rows.
    """
    k = centers.numel()
    z = centers.to(q.dtype)
    gz = (g * (1.0 - d)).unsqueeze(-1) * z  # (*batch, K)
    r = r.unsqueeze(-1)
    tz = torch.clamp(r + gz, z[0], z[-1])
    tz_idx = torch.nan_to_num(tz, nan=0.0).contiguous()
    lower = (torch.bucketize(tz_idx, z, right=True) - 1).clamp(0, k - 2)
    z_lo, z_hi = z[lower], z[lower + 1]
    # Tz - z_lo as r + (gamma z_j - z_lo): no cancellation of r against a large |z| (exact
    # for gamma = 1); clamping the ratio handles the clamped ends.
    frac = ((r + (gz - z_lo)) / (z_hi - z_lo)).clamp_(0.0, 1.0)
    out = torch.zeros_like(q)
    out.scatter_add_(-1, lower, q * (1.0 - frac))
    out.scatter_add_(-1, lower + 1, q * frac)
    return out
