"""The private ops behind :mod:`hlgauss_torch.functional`: the one caller of the kernels.

``CE_n = -sum_j p_nj log_softmax(l_n)_j`` with the reduction folded into the target
(``loss = sum_n r_n CE_n``), against a dense target or a window of adjacent bins per row. The
pipelines here (:func:`hl_gauss_ce`, :func:`two_hot_ce`, :func:`probs_ce`, :func:`projection`,
:func:`softmax_value`) check the tensors of one call, ask :func:`hlgauss_torch._backend.pick`
for the implementation and run it: the native kernels (:mod:`hlgauss_torch.native._ops`), or
the targets of :mod:`hlgauss_torch._targets` with the PyTorch cross-entropy here.
:mod:`hlgauss_torch.functional` documents them and passes the numbers its support gives
(``min_width``, ``uniform``).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from . import _backend as B
from ._autograd import may_overwrite_saved, no_autocast
from ._targets import (
    atom_projection,
    hl_gauss_window_accurate,
    hl_gauss_window_fast,
    two_hot_pair,
)
from ._validation import (
    check_bins,
    check_same_device,
    check_support_device,
    compute_dtype,
    nan_error,
    prepare_mask,
    prepare_target,
    window_size,
)
from .native import _ops as kernels

_SCATTER_CHUNK_FRACTION = 16  # the backward's int64 window index stays <= 1/8 of the logits


def flat_logits(logits: Tensor, num_bins: int, dtype: torch.dtype, mask: Tensor | None) -> Tensor:
    """``(N, K)`` logits in ``dtype``, masked-out rows zeroed.

    Selected with ``where``, so a NaN or inf logit there reaches neither the loss nor any
    gradient.
    """
    # a 2-D input needs no reshape (which would add an autograd node to every step)
    flat = logits if logits.ndim == 2 else logits.reshape(-1, num_bins)
    if flat.dtype != dtype:
        flat = flat.to(dtype)
    if mask is None:
        return flat
    zero = torch.zeros((), dtype=dtype, device=flat.device)
    return torch.where(mask.reshape(-1, 1), flat, zero)


def flat_target(target: Tensor, dtype: torch.dtype) -> Tensor:
    """``(N,)`` targets in ``dtype``; a 1-D target of that dtype as it is (no op per call)."""
    if target.ndim == 1 and target.dtype == dtype:
        return target
    return target.reshape(-1).to(dtype)


def weigh_and_mask(loss: Tensor, weight: Tensor | None, mask: Tensor | None) -> Tensor:
    """Per-element ``weight * loss``, exactly 0 where ``mask`` is False (``where``, not ``*``)."""
    if weight is not None:
        w = weight.to(loss.dtype)
        if mask is not None:
            w = torch.where(mask, w, torch.zeros((), dtype=w.dtype, device=w.device))
        loss = loss * w
    if mask is not None:
        loss = torch.where(mask, loss, torch.zeros((), dtype=loss.dtype, device=loss.device))
    return loss


class WindowCrossEntropy(torch.autograd.Function):
    """``sum_{n, j} nw[n, j] * log_softmax(l)[n, start[n] + j]`` (or one value per row).

    ``nw = -r_n p_n`` holds the target probabilities of a window of ``k`` adjacent bins per row,
    pre-multiplied by the reduction's row factors ``r_n`` (``1/N`` for a mean). Forward: one
    ``log_softmax``, whose window is read as ``N`` contiguous runs of the flattened
    log-probabilities (``unfold`` view + ``index_select``); bins without mass add exactly 0
    (also at a ``-inf`` logit), and the row values are summed in float64. Backward:
    ``r_n softmax(l_n) + nw_n`` (``softmax - p`` per row): the saved log-probabilities are
    exponentiated in place (so the gradient is the only ``(N, K)`` buffer, about 1.3-1.6x the
    logits in peak memory) unless the graph is retained (``retain_graph=True``, ``gradcheck``),
    in which case they are copied first and a second backward stays correct. The window is
    added with a chunked ``scatter_add_``. Under ``create_graph=True`` the backward is built
    from differentiable ops instead, so the gradient can be differentiated again.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, logits: Tensor, start: Tensor, nw: Tensor, scale: float | None, per_row: bool
    ) -> Tensor:
        n, k = nw.shape
        num_bins = logits.shape[1]
        flat_start = torch.arange(0, n * num_bins, num_bins, device=start.device).add_(start)
        logp = torch.log_softmax(logits, dim=-1)
        win = logp.view(-1).unfold(0, k, 1).index_select(0, flat_start)
        rows = win.mul_(nw).masked_fill_(nw == 0, 0.0).sum(-1)
        del win
        out = rows if per_row else rows.sum(dtype=torch.float64).to(rows.dtype)
        ctx.save_for_backward(logits, logp, start, nw)
        ctx.scale, ctx.per_row = scale, per_row
        return out

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: Any, g: Tensor
    ) -> tuple[Tensor, None, None, None, None]:
        logits, logp, start, nw = ctx.saved_tensors
        n, k = nw.shape
        if ctx.per_row:
            g = g.unsqueeze(-1)
            factor = g
        elif ctx.scale is not None:
            factor = g * ctx.scale
        else:  # row factors r_n = -sum_j nw[n, j] (the target rows sum to 1)
            factor = nw.sum(-1, keepdim=True).neg() * g
        nwg = nw * g
        cols = torch.arange(k, device=logp.device)
        if torch.is_grad_enabled():  # create_graph=True: a gradient that is differentiable
            idx = start.unsqueeze(-1) + cols
            return torch.softmax(logits, -1).mul(factor).scatter_add(1, idx, nwg), *_NONE4
        grad = logp.exp_() if may_overwrite_saved() else logp.exp()  # softmax
        grad.mul_(factor)
        chunk = max(1024, grad.numel() // (_SCATTER_CHUNK_FRACTION * k))
        for r0 in range(0, n, chunk):
            idx = start[r0 : r0 + chunk].unsqueeze(-1) + cols
            grad[r0 : r0 + chunk].scatter_add_(1, idx, nwg[r0 : r0 + chunk])
            del idx
        return grad, *_NONE4


_NONE4 = (None, None, None, None)
_NATIVE_CE = frozenset((B.NATIVE_DENSE, B.NATIVE_WINDOW))


def plain_window_cross_entropy(flat: Tensor, start: Tensor, nw: Tensor, per_row: bool) -> Tensor:
    """:class:`WindowCrossEntropy` in plain PyTorch ops, for transforms and tracers."""
    logp = torch.log_softmax(flat, dim=-1)
    cols = start.unsqueeze(-1) + torch.arange(nw.shape[-1], device=start.device)
    rows = (torch.where(nw == 0, 0.0, logp.gather(-1, cols)) * nw).sum(-1)
    return rows if per_row else rows.sum()


class Folded:
    """A reduction folded into the target: ``loss = sum_n r_n CE_n`` (or per row for "none").

    A ``weight`` that needs a gradient is not folded: the rows are computed one value each
    and :func:`finish` reduces ``weight * CE`` in PyTorch, so that ``d loss / d weight_n``
    is ``CE_n`` (divided by the count for a mean).
    """

    __slots__ = ("per_row", "reduction", "rows", "scale")

    def __init__(
        self,
        n: int,
        reduction: str,
        weight: Tensor | None,
        mask: Tensor | None,
        dtype: torch.dtype,
    ) -> None:
        self.reduction = reduction
        self.per_row = reduction == "none" or (
            weight is not None and weight.requires_grad and torch.is_grad_enabled()
        )
        self.scale: float | None = None
        self.rows: Tensor | None = None
        if self.per_row:
            return
        if weight is None and mask is None:
            self.scale = 1.0 / max(n, 1) if reduction == "mean" else 1.0
            return
        if weight is not None:
            r = weight.reshape(-1).to(dtype)
        else:
            r = torch.ones(n, dtype=dtype, device=mask.device)  # type: ignore[union-attr]
        if mask is not None:
            m = mask.reshape(-1)
            r = torch.where(m, r, torch.zeros((), dtype=dtype, device=r.device))
            if reduction == "mean":
                r = r / m.sum().clamp_min(1).to(dtype)
        elif reduction == "mean":
            r = r / max(n, 1)
        self.rows = r

    def scaled(self, p: Tensor, inplace: bool = True) -> Tensor:
        """``-r_n p_n`` (``-p`` for per-row output); in place when ``p`` is a temporary."""
        if self.per_row:
            factor: Tensor | float = -1.0
        elif self.scale is not None:
            factor = -self.scale
        else:
            factor = self.rows.neg().unsqueeze(-1)  # type: ignore[union-attr]
        return p.mul_(factor) if inplace else p * factor


def dense_cross_entropy(
    flat: Tensor, p: Tensor, fold: Folded, path: str, inplace: bool = True
) -> Tensor:
    """``CE`` with a dense ``(N, K)`` target.

    The native kernel where ``path`` says so (large batches), else log_softmax + dot: the
    fewest autograd nodes, which is what small batches pay for.
    """
    if path in _NATIVE_CE:  # p as it is, no copy
        return kernels.probs_cross_entropy(flat, p, fold.rows, fold.scale or 1.0, fold.per_row)
    return logp_dot(flat, fold.scaled(p, inplace), fold.per_row)


def logp_dot(flat: Tensor, nw: Tensor, per_row: bool) -> Tensor:
    """``sum nw * log_softmax(flat)`` (per row, or in total) through PyTorch's autograd.

    Bins without target mass add exactly 0, also where a logit is ``-inf`` (``0 * -inf`` would
    make the loss NaN). Any strides.
    """
    logp = torch.where(nw == 0, 0.0, torch.log_softmax(flat, dim=-1))
    if per_row:
        return torch.linalg.vecdot(logp, nw)
    return torch.dot(logp.reshape(-1), nw.reshape(-1))


def window_cross_entropy(flat: Tensor, start: Tensor, p: Tensor, fold: Folded, path: str) -> Tensor:
    """``CE`` with a target given in a window of bins per row (``start (N,)``, ``p (N, k)``)."""
    nw = fold.scaled(p)
    if path in _NATIVE_CE:
        return kernels.cross_entropy(flat, start, nw, fold.per_row)
    if path == B.PLAIN_WINDOW:
        return plain_window_cross_entropy(flat, start, nw, fold.per_row)
    return WindowCrossEntropy.apply(flat.contiguous(), start, nw, fold.scale, fold.per_row)


def finish(
    out: Tensor, batch: torch.Size, fold: Folded, weight: Tensor | None, mask: Tensor | None
) -> Tensor:
    if not fold.per_row:
        return out
    loss = weigh_and_mask(out.reshape(batch), weight, mask)
    if fold.reduction == "none":
        return loss
    total = loss.sum()
    if fold.reduction == "sum":
        return total
    if mask is None:
        return total / max(out.numel(), 1)
    return total / mask.sum().clamp_min(1).to(total.dtype)


# --------------------------------------------------------------------------------------------
# the loss pipelines: one call's checks, the backend's choice, the computation
# --------------------------------------------------------------------------------------------

_FUSED = frozenset((B.NATIVE_ROWS, B.NATIVE_EDGES))


def _check_call(
    logits: Tensor,
    support: Tensor,
    support_name: str,
    num_bins: int,
    target: Tensor,
    weight: Tensor | None,
    mask: Tensor | None,
) -> tuple[torch.Size, torch.dtype]:
    """Shape and device checks of one loss call; returns the batch shape and compute dtype."""
    check_bins(logits, num_bins)
    check_support_device(logits, support, support_name, "logits")
    check_same_device(logits, "logits", target=target, weight=weight, mask=mask)
    return logits.shape[:-1], compute_dtype(logits.dtype)


def _flat_inputs(
    logits: Tensor,
    target: Tensor,
    batch: torch.Size,
    dtype: torch.dtype,
    reduction: str,
    weight: Tensor | None,
    mask: Tensor | None,
    nan_policy: str,
    check_nan: bool,
) -> tuple[Tensor, Tensor, Folded, Tensor | None, Tensor | None]:
    """``(N, K)`` logits, ``(N,)`` targets and the folded reduction, after the NaN policy.

    Returns them with the ``mask`` and ``weight`` shaped to ``batch`` (``nan_policy="ignore"``
    adds the NaN targets to the mask); ``check_nan`` runs the eager NaN check.
    """
    target, mask, weight = prepare_target(target, batch, mask, weight, nan_policy, check_nan)
    flat = flat_logits(logits, logits.shape[-1], dtype, mask)
    t = flat_target(target, dtype)
    if mask is not None:  # 0 where masked out, so no NaN reaches a kernel
        t = torch.where(mask.reshape(-1), t, torch.zeros((), dtype=dtype, device=t.device))
    return flat, t, Folded(flat.shape[0], reduction, weight, mask, dtype), mask, weight


def _native_result(
    out: Tensor,
    nans: int,
    nan_policy: str,
    validate_args: bool,
    batch: torch.Size,
    fold: Folded,
    weight: Tensor | None,
    mask: Tensor | None,
) -> Tensor:
    """A fused kernel's loss, after the NaN policy for the ``nans`` targets it counted."""
    if nans and validate_args and nan_policy == "raise":
        raise nan_error(nans)
    return finish(out, batch, fold, weight, mask)


def hl_gauss_ce(
    logits: Tensor,
    target: Tensor,
    edges: Tensor,
    sigma: float,
    reduction: str,
    weight: Tensor | None,
    mask: Tensor | None,
    out_of_range: str,
    nan_policy: str,
    validate_args: bool,
    min_width: float,
    uniform: tuple[float, float] | None,
) -> Tensor:
    """:func:`hlgauss_torch.functional.hl_gauss_loss` with the support's narrowest bin.

    ``uniform`` is ``(edges[0], bin_width)`` for uniform edges (fewer ops, an arithmetic bin
    lookup). Each target's window covers 6 sigma on each side (9 in float64).
    """
    num_bins = edges.numel() - 1
    batch, dtype = _check_call(logits, edges, "edges", num_bins, target, weight, mask)
    device_type = logits.device.type
    window = window_size(sigma, min_width, num_bins, dtype)
    op = "hl_gauss" if out_of_range == "clip" else "hl_gauss_truncate"
    path = B.pick(op, device_type, dtype, logits.numel(), window)
    fused = path in _FUSED  # the kernel builds the target and counts NaN targets on the way
    check_nan = validate_args and not fused
    inputs = _flat_inputs(
        logits, target, batch, dtype, reduction, weight, mask, nan_policy, check_nan
    )
    flat, t, fold, mask, weight = inputs
    with no_autocast(device_type):
        if fused:
            scale = fold.scale or 1.0
            if path == B.NATIVE_ROWS:
                out, nans = kernels.row_target_cross_entropy(
                    flat, t, "hl_gauss", edges, uniform, fold.rows, scale, fold.per_row,
                    sigma=sigma, window=window,
                )  # fmt: skip
            else:
                out, nans = kernels.hl_gauss_cross_entropy(
                    flat, t, edges, sigma, window, uniform, fold.rows, scale, fold.per_row
                )
            return _native_result(out, nans, nan_policy, validate_args, batch, fold, weight, mask)
        if path in B.DENSE_PATHS:
            window = num_bins
        if out_of_range == "clip":
            start, p = hl_gauss_window_fast(t, edges, sigma, window, uniform)
        else:
            start, p = hl_gauss_window_accurate(t, edges, sigma, window, out_of_range, min_width)
        if start is None:
            out = dense_cross_entropy(flat, p, fold, path)
        else:
            out = window_cross_entropy(flat, start, p, fold, path)
        return finish(out, batch, fold, weight, mask)


def two_hot_ce(
    logits: Tensor,
    target: Tensor,
    centers: Tensor,
    reduction: str,
    weight: Tensor | None,
    mask: Tensor | None,
    nan_policy: str,
    validate_args: bool,
    uniform: tuple[float, float] | None,
) -> Tensor:
    """:func:`hlgauss_torch.functional.two_hot_loss` with the centres' spacing.

    ``uniform`` is ``(centers[0], spacing)`` for uniform centres (the kernels then locate the
    pair arithmetically).
    """
    batch, dtype = _check_call(logits, centers, "centers", centers.numel(), target, weight, mask)
    device_type = logits.device.type
    path = B.pick("two_hot", device_type, dtype, logits.numel())
    # the kernel builds the pair in each row and counts NaN targets on the way
    check_nan = validate_args and path != B.NATIVE_ROWS
    inputs = _flat_inputs(
        logits, target, batch, dtype, reduction, weight, mask, nan_policy, check_nan
    )
    flat, t, fold, mask, weight = inputs
    if path == B.NATIVE_ROWS:
        out, nans = kernels.row_target_cross_entropy(
            flat, t, "two_hot", centers, uniform, fold.rows, fold.scale or 1.0, fold.per_row
        )
        return _native_result(out, nans, nan_policy, validate_args, batch, fold, weight, mask)
    with no_autocast(device_type):
        index, weights = two_hot_pair(t, centers)
        if path in B.DENSE_PATHS:
            p = torch.zeros_like(flat, memory_format=torch.contiguous_format)
            p.scatter_(1, index, weights)
            out = dense_cross_entropy(flat, p, fold, path)
        else:
            out = window_cross_entropy(flat, index[:, 0], weights, fold, path)
        return finish(out, batch, fold, weight, mask)


def probs_ce(
    logits: Tensor,
    target_probs: Tensor,
    reduction: str,
    weight: Tensor | None,
    mask: Tensor | None,
) -> Tensor:
    """:func:`hlgauss_torch.functional.cross_entropy_with_probs` after its argument checks."""
    if target_probs.shape != logits.shape:
        raise ValueError(
            f"target_probs has shape {tuple(target_probs.shape)} but logits have shape "
            f"{tuple(logits.shape)}: they must be equal"
        )
    check_same_device(logits, "logits", target_probs=target_probs, weight=weight, mask=mask)
    batch = logits.shape[:-1]
    mask, weight = prepare_mask(batch, mask, weight)
    dtype = compute_dtype(logits.dtype)
    num_bins = logits.shape[-1]
    device_type = logits.device.type
    path = B.pick("probs", device_type, dtype, logits.numel())
    with no_autocast(device_type):
        flat = flat_logits(logits, num_bins, dtype, mask)
        p = target_probs.detach().reshape(-1, num_bins).to(dtype)
        if mask is not None:
            m = mask.reshape(-1, 1)
            p = torch.where(m, p, torch.zeros((), dtype=dtype, device=p.device))
        fold = Folded(flat.shape[0], reduction, weight, mask, dtype)
        out = dense_cross_entropy(flat, p, fold, path, inplace=False)
        return finish(out, batch, fold, weight, mask)


def projection(q: Tensor, r: Tensor, g: Tensor, d: Tensor, centers: Tensor) -> Tensor:
    """:func:`hlgauss_torch.functional.categorical_projection` after its argument checks.

    ``q (*batch, K)`` in the compute dtype; ``r``, ``d`` of the batch's shape; ``g`` 0-d or of
    the batch's shape.
    """
    k = centers.numel()
    if B.pick("projection", q.device.type, q.dtype, q.numel()) == B.NATIVE:
        out = kernels.c51_project(
            q.reshape(-1, k), r.reshape(-1), g.reshape(-1), d.reshape(-1), centers
        )
        return out.reshape(q.shape)
    return atom_projection(q, r, g, d, centers)


def expectation(probs: Tensor, centers: Tensor, balanced: bool) -> Tensor:
    """``sum_i p_i c_i`` over the last dimension: one matrix product, or in mirrored pairs.

    ``balanced``: ``sum_{i < m} (p_i c_i + p_{K-1-i} c_{K-1-i})`` (``m = K // 2``) plus the
    middle term for odd ``K``; see :func:`hlgauss_torch.functional.probs_to_value`.
    """
    if not balanced:
        return torch.matmul(probs, centers)
    k = centers.numel()
    m = k // 2
    terms = probs * centers
    pairs = terms[..., :m].flip(-1) + terms[..., k - m :]
    out = pairs.sum(-1)
    return terms[..., m] + out if k % 2 else out


def softmax_value(logits: Tensor, centers: Tensor, balanced: bool = False) -> Tensor:
    """:func:`hlgauss_torch.functional.value_from_logits` after its argument checks."""
    dtype = compute_dtype(logits.dtype)
    device_type = logits.device.type
    requires_grad = logits.requires_grad or centers.requires_grad
    op = "balanced_expected_value" if balanced else "expected_value"
    path = B.pick(op, device_type, dtype, logits.numel(), 0, requires_grad)
    if path == B.NATIVE:
        flat = logits.reshape(-1, logits.shape[-1])
        if flat.dtype != dtype:
            flat = flat.to(dtype)
        return kernels.softmax_expectation(flat, centers).view(logits.shape[:-1])
    with no_autocast(device_type):
        probs = torch.softmax(logits.to(dtype), dim=-1)
        return expectation(probs, centers.to(dtype), balanced)
