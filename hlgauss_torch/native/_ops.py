"""The kernels' Python side: ``ctypes`` calls and the autograd Functions around them.

Every function here expects CPU float32/float64 tensors of the compute dtype and loaded kernels
(:func:`hlgauss_torch._backend.pick` checks both before choosing a native path).
"""

from __future__ import annotations

import ctypes
import math
from typing import Any

import torch
from torch import Tensor

from .._autograd import may_overwrite_saved, needs_graph
from ._abi import (
    MAX_ROW_WINDOW,
    TARGET_ERF,
    TARGET_GAUSS,
    TARGET_PROBS,
    TARGET_TWO_HOT,
    TARGET_WEIGHTS,
)
from ._loader import KERNELS
from ._threads import ROW_TARGET_GRAIN, TARGET_GRAIN, threads

_INV_SQRT2 = 1.0 / math.sqrt(2.0)  # Phi(x) = (1 + erf(x / sqrt 2)) / 2

__all__ = [
    "c51_project",
    "cross_entropy",
    "hl_gauss_cross_entropy",
    "probs_cross_entropy",
    "row_target_cross_entropy",
    "softmax_expectation",
]


def _ptr(t: Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _dense(t: Tensor, dtype: torch.dtype) -> Tensor:
    """``t`` in ``dtype`` and contiguous, without a call when it already is."""
    if t.dtype != dtype:
        t = t.to(dtype)
    return t if t.is_contiguous() else t.contiguous()


class _NativeCrossEntropy(torch.autograd.Function):
    """``sum_{n,j} nw[n, j] log_softmax(l_n)[start_n + j]`` (or one value per row), in C.

    ``nw (N, k)`` is each row's window of target weights, negated and scaled by the
    reduction's row factors (``-r_n p_n``), ``start (N,)`` its first bin (``None``: dense,
    ``k = K``). ``tgt`` holds ``nw`` itself (``kind`` 0) or, for the clipped HL-Gauss target,
    ``erf`` of the window's standardised edges, ``(N, k + 1)``, with the row factors ``rows
    (N,)`` or ``scale`` (``kind`` 1; see ``kernels.c``), or dense probabilities ``p`` with
    those row factors (``kind`` 4: ``nw = -r_n p_n``). The gradient is
    ``g_n (nw_n - W_n softmax(l_n))`` with ``W_n = sum_j nw[n, j]``.

    When the logits need a gradient, the forward computes it for ``g = 1`` in the same pass
    over each row (the row is read from memory once, not once per direction) and the backward
    only scales it by ``g`` (nothing to do for the usual ``loss.backward()``). The gradient is
    then the only ``(N, K)`` buffer. Unless the graph
    is retained, the backward hands that buffer over instead of copying it.
    """

    @staticmethod
    def forward(ctx: Any, logits: Tensor, call: _Call) -> Tensor:  # type: ignore[override]
        with_grad = ctx.needs_input_grad[0]
        out, total, grad = _ce_kernel(logits, call, with_grad)
        if with_grad:
            ctx.save_for_backward(logits)
            ctx.kind, ctx.tgt, ctx.rows, ctx.scale = call.kind, call.tgt, call.rows, call.scale
        return _forward_result(ctx, grad, call.per_row, out, total, logits.dtype)

    @staticmethod
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        return _backward(ctx, g, 2)


class _Call:
    """One ``hlg_ce_forward`` call's inputs but the logits (see :class:`_NativeCrossEntropy`).

    One object, so that the autograd function takes two arguments (each argument of
    ``Function.apply`` costs time on every call).
    """

    __slots__ = ("kind", "per_row", "rows", "scale", "start", "tgt")

    def __init__(
        self,
        start: Tensor | None,
        tgt: Tensor,
        kind: int,
        rows: Tensor | None,
        scale: float,
        per_row: bool,
    ) -> None:
        self.start, self.tgt, self.kind = start, tgt, kind
        self.rows, self.scale, self.per_row = rows, scale, per_row


def _ce_kernel(
    logits: Tensor, call: _Call, with_grad: bool
) -> tuple[Tensor | None, float, Tensor | None]:
    """One ``hlg_ce_forward`` call: per-row values (or None), their sum, the gradient."""
    n, num_bins = logits.shape
    out = torch.empty(n, dtype=logits.dtype) if call.per_row else None
    grad = torch.empty_like(logits) if with_grad else None
    total = KERNELS[logits.dtype]["ce_forward"](
        logits.data_ptr(),
        n,
        num_bins,
        _ptr(call.start),
        call.tgt.data_ptr(),
        call.tgt.shape[1] - (call.kind == TARGET_ERF),
        call.kind,
        _ptr(call.rows),
        call.scale,
        _ptr(out),
        _ptr(grad),
        threads(logits.numel()),
    )
    return out, total, grad


def _cross_entropy_call(logits: Tensor, call: _Call) -> Tensor:
    """:class:`_NativeCrossEntropy` where a graph is built, else the kernel without gradient."""
    if needs_graph(logits):
        return _NativeCrossEntropy.apply(logits, call)  # type: ignore[no-any-return]
    out, total, _ = _ce_kernel(logits, call, False)
    return out if out is not None else torch.full((), total, dtype=logits.dtype)


def _forward_result(
    ctx: Any,
    grad: Tensor | None,
    per_row: bool,
    out: Tensor | None,
    total: float,
    dtype: torch.dtype,
) -> Tensor:
    """The native Functions' output (per-row values, or the 0-d total); keeps the gradient."""
    ctx.grad, ctx.per_row = grad, per_row
    return out if out is not None else torch.full((), total, dtype=dtype)


def _backward(ctx: Any, g: Tensor, inputs: int) -> tuple[Tensor | None, ...]:
    """The native Functions' backward: the logits' gradient and ``None`` for the other inputs.

    Without ``create_graph`` (grad mode off in the backward) this is the forward's gradient
    scaled by ``g``. Under ``create_graph=True`` the same value is returned as a function of
    the logits and ``g``, so it can be differentiated again: the kernel's gradient ``G`` (for
    ``g = 1``) enters as ``g G + g W (s - s.detach())`` with ``s = softmax(l)`` from the saved
    logits, which is ``g G`` exactly and has the derivative of ``g (W s - r p)``.
    """
    if not torch.is_grad_enabled():
        return (_scaled_gradient(ctx, g),) + (None,) * (inputs - 1)
    (logits,) = ctx.saved_tensors
    first: Tensor = ctx.grad
    factor = g.to(first.dtype)
    if ctx.per_row:
        factor = factor.unsqueeze(-1)
    s = torch.softmax(logits, -1)
    grad = first * factor + (_softmax_weights(ctx) * factor) * (s - s.detach())
    return (grad,) + (None,) * (inputs - 1)


def _softmax_weights(ctx: Any) -> Tensor | float:
    """``W_n`` of the gradient ``W_n softmax(l_n) - r_n p_n``: ``(N, 1)``, or a number."""
    r = ctx.scale if ctx.rows is None else ctx.rows.unsqueeze(-1)
    if ctx.kind == TARGET_WEIGHTS:  # nw given: W_n = -sum_j nw[n, j]
        return -ctx.tgt.sum(-1, keepdim=True)  # type: ignore[no-any-return]
    if ctx.kind == TARGET_PROBS:  # p given: W_n = r_n sum_j p[n, j]
        return r * ctx.tgt.sum(-1, keepdim=True)  # type: ignore[no-any-return]
    return r  # type: ignore[no-any-return]  # targets built by the kernels sum to 1


def _scaled_gradient(ctx: Any, g: Tensor) -> Tensor:
    """The native forward's gradient (for ``g = 1``) scaled by the upstream gradient ``g``."""
    grad: Tensor | None = ctx.grad
    if grad is None:  # handed over to an earlier backward: autograd's own error says so
        ctx.saved_tensors  # noqa: B018 - raises "Trying to backward through the graph a second time"
        raise RuntimeError("the native cross-entropy's gradient was already used")
    g = g.to(grad.dtype)
    factor = g.unsqueeze(-1) if ctx.per_row else g
    if may_overwrite_saved():  # hand the buffer over (no copy): the graph is not reused
        ctx.grad = None
        if ctx.per_row or g.item() != 1.0:  # a CPU scalar: no device sync
            grad.mul_(factor)
        return grad
    return grad * factor


class _RowTarget:
    """One call's target for ``hlg_ce_targets``, which builds it inside each row from ``y``.

    Carries everything but the logits, so that the autograd function takes two arguments
    (each argument of ``Function.apply`` costs about 0.4 us); ``nans`` is set by the call.
    """

    __slots__ = (
        "c", "inv_width", "kind", "lo", "nans", "per_row", "rows", "scale", "support",
        "uniform", "window", "y",
    )  # fmt: skip

    def __init__(
        self,
        kind: int,
        y: Tensor,
        support: Tensor,
        window: int,
        c: float,
        uniform: bool,
        lo: float,
        inv_width: float,
        rows: Tensor | None,
        scale: float,
        per_row: bool,
    ) -> None:
        self.kind, self.y, self.support, self.window, self.c = kind, y, support, window, c
        self.uniform, self.lo, self.inv_width = int(uniform), lo, inv_width
        self.rows, self.scale, self.per_row = rows, scale, per_row
        self.nans = 0


class _NativeRowTargetCrossEntropy(torch.autograd.Function):
    """:class:`_NativeCrossEntropy` with each row's target built in the kernel from ``spec.y``.

    HL-Gauss (clipped) or Two-Hot, as ``spec`` says: no target array is allocated, so the
    gradient is the only buffer of the logits' size, and the whole loss is one kernel call.
    The number of NaN targets is left in ``spec.nans``.
    """

    @staticmethod
    def forward(ctx: Any, logits: Tensor, spec: _RowTarget) -> Tensor:  # type: ignore[override]
        with_grad = ctx.needs_input_grad[0]
        out, total, grad = _row_target_kernel(logits, spec, with_grad)
        if with_grad:
            ctx.save_for_backward(logits)
            ctx.kind, ctx.tgt, ctx.rows, ctx.scale = spec.kind, None, spec.rows, spec.scale
        return _forward_result(ctx, grad, spec.per_row, out, total, logits.dtype)

    @staticmethod
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        return _backward(ctx, g, 2)


def _row_target_kernel(
    logits: Tensor, spec: _RowTarget, with_grad: bool
) -> tuple[Tensor | None, float, Tensor | None]:
    """One ``hlg_ce_targets`` call: per-row values (or None), their sum, the gradient."""
    n, num_bins = logits.shape
    out = torch.empty(n, dtype=logits.dtype) if spec.per_row else None
    grad = torch.empty_like(logits) if with_grad else None
    nans = ctypes.c_int64(0)
    total = KERNELS[logits.dtype]["ce_targets"](
        logits.data_ptr(),
        n,
        num_bins,
        spec.kind,
        spec.y.data_ptr(),
        spec.support.data_ptr(),
        spec.window,
        spec.c,
        spec.uniform,
        spec.lo,
        spec.inv_width,
        _ptr(spec.rows),
        spec.scale,
        _ptr(out),
        _ptr(grad),
        ctypes.addressof(nans),
        threads(logits.numel(), ROW_TARGET_GRAIN[spec.kind]),
    )
    spec.nans = nans.value
    return out, total, grad


def cross_entropy(logits: Tensor, start: Tensor | None, nw: Tensor, per_row: bool) -> Tensor:
    """The native fused cross-entropy with given target weights; check :func:`usable` first.

    Args:
        logits: ``(N, K)`` CPU float32/float64 logits.
        start: ``(N,)`` first bin of each row's window, in ``[0, K - k]`` (not checked), or
            ``None`` for a dense target.
        nw: ``(N, k)`` negated, pre-scaled target window (``k = K`` when ``start`` is None).
        per_row: Return ``(N,)`` row values instead of their sum.
    """
    logits = logits.contiguous()
    nw = nw.to(logits.dtype).contiguous()
    if start is not None:
        start = start.to(torch.int64).contiguous()
    return _cross_entropy_call(logits, _Call(start, nw, TARGET_WEIGHTS, None, 1.0, per_row))


def probs_cross_entropy(
    logits: Tensor, p: Tensor, rows: Tensor | None, scale: float, per_row: bool
) -> Tensor:
    """The native fused cross-entropy against dense target probabilities ``p (N, K)``.

    The reduction's row factors (``rows (N,)``, or ``scale``) are applied in the kernel, so
    ``p`` is read as it is: the gradient is the only new buffer of the logits' size.
    """
    logits = logits.contiguous()
    p = _dense(p, logits.dtype)
    rows = None if rows is None else _dense(rows, logits.dtype)
    return _cross_entropy_call(logits, _Call(None, p, TARGET_PROBS, rows, scale, per_row))


def _target_inputs(
    target: Tensor,
    support: Tensor,
    uniform: tuple[float, float] | None,
    rows: Tensor | None,
    dtype: torch.dtype,
) -> tuple[Tensor, Tensor, Tensor | None, float, float]:
    """The target kernels' inputs: targets, support and row factors in ``dtype``.

    All contiguous, followed by the uniform support's origin and inverse spacing (placeholders
    that the kernels ignore for a custom support).
    """
    lo, spacing = uniform if uniform is not None else (0.0, 1.0)
    rows = None if rows is None else _dense(rows, dtype)
    return _dense(target, dtype), _dense(support, dtype), rows, lo, 1.0 / spacing


def hl_gauss_cross_entropy(
    logits: Tensor,
    target: Tensor,
    edges: Tensor,
    sigma: float,
    window: int,
    uniform: tuple[float, float] | None,
    rows: Tensor | None,
    scale: float,
    per_row: bool,
) -> tuple[Tensor, int]:
    """The clipped HL-Gauss cross-entropy with its target built in C (paper §3.1).

    Targets are clamped into the support; each row's ``window`` bins around the target (all
    ``K`` when ``window >= K``) get ``erf`` differences of the Gaussian, renormalised: the
    maths of ``_targets.hl_gauss_window_fast``, with only the ``erf`` left to PyTorch.

    Args:
        logits: ``(N, K)`` CPU float32/float64 logits.
        target: ``(N,)`` targets.
        edges: ``(K + 1,)`` increasing edges.
        sigma: The Gaussian's standard deviation (value units).
        window: Bins per row.
        uniform: ``(edges[0], bin_width)`` for uniform edges (arithmetic bin lookup).
        rows: ``(N,)`` row factors ``r_n`` of the reduction, or ``None`` to use ``scale``.
        scale: The row factor when ``rows`` is None (``1/N`` for a mean, 1 for a sum or
            per-row values).
        per_row: Return ``(N,)`` row values instead of their weighted sum.

    Returns:
        The loss and the number of NaN targets (their rows are NaN; the caller raises).
    """
    logits = logits.contiguous()
    dtype = logits.dtype
    n, num_bins = logits.shape
    window = min(window, num_bins)
    y, e, rows, lo, inv_width = _target_inputs(target, edges, uniform, rows, dtype)
    x = torch.empty(n, window + 1, dtype=dtype)
    start = torch.empty(n, dtype=torch.int64) if window < num_bins else None
    nans = KERNELS[dtype]["gauss_edges"](
        y.data_ptr(),
        n,
        e.data_ptr(),
        num_bins,
        window,
        _INV_SQRT2 / sigma,
        int(uniform is not None),
        lo,
        inv_width,
        _ptr(start),
        x.data_ptr(),
        threads(x.numel(), TARGET_GRAIN["gauss_edges"]),
    )
    x.erf_()
    out = _cross_entropy_call(logits, _Call(start, x, TARGET_ERF, rows, scale, per_row))
    return out, int(nans)


def row_target_cross_entropy(
    logits: Tensor,
    target: Tensor,
    kind: str,
    support: Tensor,
    uniform: tuple[float, float] | None,
    rows: Tensor | None,
    scale: float,
    per_row: bool,
    sigma: float = 1.0,
    window: int = 2,
) -> tuple[Tensor, int]:
    """The cross-entropy against a target built inside the kernel, row by row, in one call.

    ``kind`` ``"hl_gauss"``: the clipped HL-Gauss target of :func:`hl_gauss_cross_entropy`
    (``support`` the ``K + 1`` edges, ``window <= MAX_ROW_WINDOW`` bins per row, ``erf`` this
    file's vectorised one in float32 and libm's in float64). ``"two_hot"``: the Two-Hot pair
    (``support`` the ``K`` atoms). ``uniform`` is ``(origin, spacing)`` of a uniform support.
    Nothing of the logits' size is allocated but the gradient.

    Returns:
        The loss and the number of NaN targets (their rows are NaN; the caller raises).
    """
    logits = logits.contiguous()
    dtype = logits.dtype
    y, z, rows, lo, inv_width = _target_inputs(target, support, uniform, rows, dtype)
    if kind == "hl_gauss":
        window, c, code = min(window, logits.shape[1]), _INV_SQRT2 / sigma, TARGET_GAUSS
        if window > MAX_ROW_WINDOW:
            raise ValueError(
                f"window={window} bins per row exceeds MAX_ROW_WINDOW={MAX_ROW_WINDOW}; use "
                "hl_gauss_cross_entropy, which takes any window"
            )
    else:
        window, c, code = 2, 0.0, TARGET_TWO_HOT
    spec = _RowTarget(
        code, y, z, window, c, uniform is not None, lo, inv_width, rows, scale, per_row
    )
    if needs_graph(logits):
        out = _NativeRowTargetCrossEntropy.apply(logits, spec)
    else:
        values, total, _ = _row_target_kernel(logits, spec, False)
        out = values if values is not None else torch.full((), total, dtype=dtype)
    return out, spec.nans


def c51_project(
    q: Tensor, rewards: Tensor, discounts: Tensor, dones: Tensor, centers: Tensor
) -> Tensor:
    """C51's projection in C (paper eq. 3.4); see ``functional.categorical_projection``.

    ``q (N, K)`` probabilities, ``(N,)`` rewards and dones, ``(N,)`` or one-element discounts,
    all in the compute dtype.
    """
    dtype = q.dtype
    q, r, d = _dense(q, dtype), _dense(rewards, dtype), _dense(dones, dtype)
    z, g = _dense(centers, dtype), _dense(discounts, dtype)
    n, num_bins = q.shape
    out = torch.empty_like(q)
    KERNELS[dtype]["c51_project"](
        q.data_ptr(),
        n,
        num_bins,
        r.data_ptr(),
        g.data_ptr(),
        int(g.numel() > 1),
        d.data_ptr(),
        z.data_ptr(),
        out.data_ptr(),
        threads(out.numel(), TARGET_GRAIN["c51_project"]),
    )
    return out


def softmax_expectation(logits: Tensor, centers: Tensor) -> Tensor:
    """``sum_j softmax(l_n)_j c_j`` for each row of ``(N, K)`` compute-dtype logits, in C.

    No autograd (the caller checks that no gradient is needed): one pass over the logits
    after their max, nothing stored but the ``(N,)`` result. See
    ``functional.value_from_logits``.
    """
    logits = logits.contiguous()
    dtype = logits.dtype
    c = _dense(centers, dtype)
    n, num_bins = logits.shape
    out = torch.empty(n, dtype=dtype)
    KERNELS[dtype]["expected_value"](
        logits.data_ptr(), n, num_bins, c.data_ptr(), out.data_ptr(), threads(logits.numel())
    )
    return out
