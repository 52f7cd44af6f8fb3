"""Faster HL-Gauss / Two-Hot loss prototypes, measured side by side by ``loss_speed.py``.

Not part of the package: these are candidates for ``hlgauss_torch/functional.py``, kept here so
the benchmark can time them against the current implementation in the same process. Scope is
what the benchmark needs: float32 (or float64) logits of shape ``(*batch, K)``, a uniform
support, ``out_of_range="clip"``, ``reduction`` in ``{"mean", "sum"}``, no weight or mask. A
production version keeps the package's general path for everything else.

What is different from the package's current path (each item measured in loss_speed.md):

1. **One fused ``log_softmax`` in the forward instead of ``logsumexp``.** On CPU,
   ``torch.logsumexp`` is composite (``amax``, ``self - max`` into a fresh (N, K) temporary,
   ``exp_``, ``sum``, ``log``): four passes and a full-size temporary. ``log_softmax`` is one
   vectorised kernel. With ``sum_i p_i = 1``, ``CE = -sum_i p_i log_softmax(l)_i``.
2. **The saved log-probabilities become the gradient in place** (``exp_``), so the backward
   allocates nothing of size (N, K) beyond the gradient itself: peak extra memory is about
   1.0x the logits plus the (small) window target. (A second backward through the same graph,
   ``retain_graph=True``, then fails with autograd's "modified by an inplace operation" error
   instead of returning a wrong gradient.)
3. **The reduction is folded into the Function**: the target is pre-scaled by ``-1/N`` (mean)
   or ``-1`` (sum), the forward is one ``torch.dot`` and returns the scalar loss, so there is
   no separate ``mean`` node and the backward multiplies by a 0-d tensor, never by an
   ``(N, 1)`` broadcast of per-row gradients.
4. **The window of bins is found arithmetically on a uniform grid** (``floor((y - e0) / w)``)
   instead of ``bucketize`` + ``edges[cols]`` advanced indexing; the standardised edges of the
   window are ``base(y) + arange(k + 1) * w / (sigma sqrt 2)``, one broadcast add.
5. **``erf`` differences inside the window, no erfc orientation.** With ``clip`` the target
   lies inside the support, so the in-window mass is at least about 0.5 and the normaliser
   never underflows; the absolute error of each bin mass is at float32 resolution (~1e-7),
   which is all the loss and its gradient can see. (The package's ``erfc`` orientation keeps
   *relative* tail precision, which matters for ``transform_to_probs`` and ``truncate``, not
   for the clipped loss.) This removes ~10 elementwise ops (abs, 2 where, 2 compares, ...).
6. **Dense target below a size threshold.** Below ~30-60K logits the cost is op dispatch, and
   a dense erf target over all K + 1 edges needs fewer ops than the window's index
   bookkeeping; the backward is then the single fused ``_log_softmax_backward_data`` kernel.
   ``HLGaussAuto`` picks by ``N * K`` (a shape-only, compile-friendly branch).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

__all__ = [
    "HLGaussAuto",
    "HLGaussDenseNativeProto",
    "HLGaussDenseProto",
    "HLGaussWindowProto",
    "TwoHotProto",
]

_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_WINDOW_SIGMAS = 6.0
#: ``N * K`` at or below which :class:`HLGaussAuto` uses the dense target (set from the
#: measurements in ``loss_speed.md``; dispatch-bound below, bandwidth-bound above).
DENSE_MAX_LOGITS = 64 * 1024


class _SparseLogSoftmaxCE(torch.autograd.Function):
    """``loss = sum_{rows, j} nw_j * log_softmax(l)[index_j]`` with ``nw = -scale * p``.

    Used by Two-Hot (``index (N, 2)``).
    """

    @staticmethod
    def forward(ctx, logits: Tensor, index: Tensor, nw: Tensor, scale: float) -> Tensor:  # type: ignore[override]
        logp = torch.log_softmax(logits, -1)
        loss = torch.dot(logp.gather(1, index).view(-1), nw.view(-1))
        ctx.save_for_backward(logp, index, nw)
        ctx.scale = scale
        return loss

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):  # type: ignore[override]
        logp, index, nw = ctx.saved_tensors
        grad = logp.exp_()  # softmax, in the saved buffer
        grad.mul_(g * ctx.scale)
        grad.scatter_add_(1, index, nw * g)
        return grad, None, None, None


class _WindowLogSoftmaxCE(torch.autograd.Function):
    """Window target: ``nw (N, k)`` at columns ``start + arange(k)``; no (N, k) index saved.

    ``mode`` selects how the window is read in the forward and written in the backward:

    * ``"unfold_gather"``: ``logp.unfold(1, k, 1).gather(1, start (N, 1, 1) expanded)``; chunked
      ``scatter_add_`` in the backward (int64 index chunks at most 1/4 of the logits' bytes);
    * ``"index_select"``: the windows are contiguous runs of the flattened row-major logits, so
      ``logp.view(-1).unfold(0, k, 1)`` is a (N K - k + 1, k) *view* whose row ``i K + start_i``
      is row i's window, and ``index_select(0, i K + start_i)`` copies N runs of k floats (a
      memcpy-like kernel; ``gather`` computes an offset per element). Chunked ``scatter_add_``
      in the backward;
    * ``"index_select_copy"``: as above, and the backward reads the windows of the gradient the
      same way, adds ``nw`` and writes them back with ``index_copy_`` into the overlapping view
      (correct because different rows' windows are disjoint; relies on ``index_copy_`` not
      rejecting internally overlapping destinations, which torch 2.13 does not check).
    """

    @staticmethod
    def forward(ctx, logits: Tensor, start: Tensor, nw: Tensor, scale: float, mode: str) -> Tensor:  # type: ignore[override]
        n, k = nw.shape
        kk = logits.shape[1]
        if mode == "lean":
            # read the windows from the logits *before* log_softmax and free them, so the
            # forward never holds log-probs and windows together: sum_j nw_j logp_j =
            # sum_j nw_j l_j + scale * lse (rows of nw sum to -scale), lse = l_0 - logp_0
            flat_start = torch.arange(0, n * kk, kk, device=start.device).add_(start)
            win = logits.reshape(-1).unfold(0, k, 1).index_select(0, flat_start)
            dot = torch.dot(win.view(-1), nw.view(-1))
            del win
            logp = torch.log_softmax(logits, -1)
            lse_sum = torch.sub(logits[:, 0], logp[:, 0]).sum()
            ctx.save_for_backward(logp, start, nw)
            ctx.scale, ctx.mode = scale, mode
            return torch.add(dot, lse_sum, alpha=scale)
        logp = torch.log_softmax(logits, -1)
        if mode == "unfold_gather":
            win = logp.unfold(1, k, 1).gather(1, start.view(n, 1, 1).expand(n, 1, k))
            flat_start = start
        else:
            flat_start = torch.arange(0, n * kk, kk, device=start.device).add_(start)
            win = logp.view(-1).unfold(0, k, 1).index_select(0, flat_start)
        loss = torch.dot(win.view(-1), nw.view(-1))
        ctx.save_for_backward(logp, flat_start if mode == "index_select_copy" else start, nw)
        ctx.scale, ctx.mode = scale, mode
        return loss

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):  # type: ignore[override]
        logp, start, nw = ctx.saved_tensors
        n, k = nw.shape
        grad = logp.exp_()  # softmax, in the saved buffer
        grad.mul_(g * ctx.scale)
        nw = nw.mul_(g)  # saved buffer reused (a second backward is refused by autograd)
        if ctx.mode == "index_select_copy":
            view = grad.view(-1).unfold(0, k, 1)
            view.index_copy_(0, start, view.index_select(0, start).add_(nw))
            return grad, None, None, None, None
        cols = torch.arange(k, device=grad.device)
        chunk = max(1024, (grad.shape[0] * grad.shape[1]) // (16 * k))  # <= 1/8 of logits
        for r0 in range(0, n, chunk):
            idx = start[r0 : r0 + chunk].unsqueeze(1) + cols
            grad[r0 : r0 + chunk].scatter_add_(1, idx, nw[r0 : r0 + chunk])
            del idx  # before the next chunk's index is allocated
        return grad, None, None, None, None


class _DenseLogSoftmaxCE(torch.autograd.Function):
    """Dense ``nw (N, K) = -scale * p``; backward is one ``_log_softmax_backward_data``."""

    @staticmethod
    def forward(ctx, logits: Tensor, nw: Tensor) -> Tensor:  # type: ignore[override]
        logp = torch.log_softmax(logits, -1)
        loss = torch.dot(logp.view(-1), nw.view(-1))
        ctx.save_for_backward(logp, nw)
        return loss

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):  # type: ignore[override]
        logp, nw = ctx.saved_tensors
        # nw - softmax * rowsum(nw) = scale * (softmax - p), as sum(p) = 1
        grad = torch.ops.aten._log_softmax_backward_data(nw, logp, 1, logp.dtype)
        return grad.mul_(g), None


class _UniformHLGaussBase(nn.Module):
    def __init__(
        self,
        min_value: float,
        max_value: float,
        num_bins: int,
        sigma: float | None = None,
        sigma_ratio: float = 0.75,
        reduction: str = "mean",
        validate_args: bool = True,
    ) -> None:
        super().__init__()
        if reduction not in ("mean", "sum"):
            raise ValueError("prototype supports reduction 'mean' or 'sum'")
        width = (max_value - min_value) / num_bins
        self.sigma = float(sigma if sigma is not None else sigma_ratio * width)
        self.lo, self.hi, self.K, self.w = float(min_value), float(max_value), num_bins, width
        self.c = _INV_SQRT2 / self.sigma  # 1 / (sigma sqrt 2)
        self.reduction = reduction
        self.validate_args = validate_args
        edges = torch.linspace(min_value, max_value, num_bins + 1, dtype=torch.float64)
        self.register_buffer("edges_c", (edges * self.c).float(), persistent=False)
        half = math.ceil(_WINDOW_SIGMAS * self.sigma / width)
        self.k = min(2 * half + 1, num_bins)
        self.half = self.k // 2
        self.register_buffer(
            "offsets_c",
            (torch.arange(self.k + 1, dtype=torch.float64) * width * self.c).float(),
            persistent=False,
        )
        self.register_buffer("cols", torch.arange(self.k), persistent=False)

    def _flat(self, logits: Tensor, target: Tensor) -> tuple[Tensor, Tensor, float]:
        k = logits.shape[-1]
        if k != self.K:
            raise ValueError(f"logits have {k} bins, the support {self.K}")
        if target.shape != logits.shape[:-1]:
            target = target.reshape(logits.shape[:-1])
        if self.validate_args and bool(torch.isnan(target).any()):
            raise ValueError("target contains NaN")
        flat = logits.reshape(-1, k)
        scale = 1.0 / flat.shape[0] if self.reduction == "mean" else 1.0
        y = target.detach().reshape(-1).to(flat.dtype).clamp(self.lo, self.hi)
        return flat, y, scale

    def _dense(self, flat: Tensor, y: Tensor, scale: float) -> Tensor:
        x = torch.add(self.edges_c.to(flat.dtype), y.unsqueeze(1), alpha=-self.c)
        x.erf_()  # 2 * Phi at each edge, minus 1
        p = x[:, 1:] - x[:, :-1]  # 2 * bin masses
        z = p.sum(1, keepdim=True).mul_(-1.0 / scale)  # -(in-support mass) / scale
        nw = p.div_(z)  # -scale * p, rows sum to -scale
        return _DenseLogSoftmaxCE.apply(flat, nw)

    def _dense_native(self, flat: Tensor, y: Tensor, scale: float) -> Tensor:
        # same target; native autograd nodes (LogSoftmaxBackward + DotBackward), no Python
        # autograd.Function: the fewest dispatches for tiny batches (memory is irrelevant there)
        x = torch.add(self.edges_c, y.unsqueeze(1), alpha=-self.c).erf_()
        p = torch.diff(x, dim=1)
        nw = p.div_(p.sum(1, keepdim=True).mul_(-1.0 / scale))
        return torch.dot(torch.log_softmax(flat, -1).view(-1), nw.view(-1))

    window_mode = "index_select"

    def _window(self, flat: Tensor, y: Tensor, scale: float) -> Tensor:
        # first bin of the window: floor((y - e0) / w) - half, clamped into [0, K - k]
        start = y.mul(1.0 / self.w).add_(-self.lo / self.w - self.half).floor_()
        start.clamp_(0, self.K - self.k)
        # standardised edges of the window: (e0 + w * (start + j) - y) / (sigma sqrt 2)
        base = torch.add(start, y, alpha=-1.0 / self.w).mul_(self.w * self.c).add_(self.lo * self.c)
        x = torch.add(base.unsqueeze(1), self.offsets_c).erf_()
        p = torch.diff(x, dim=1)
        del x
        nw = p.div_(p.sum(1, keepdim=True).mul_(-1.0 / scale))
        return _WindowLogSoftmaxCE.apply(flat, start.long(), nw, scale, self.window_mode)


class HLGaussDenseProto(_UniformHLGaussBase):
    """Dense erf target over all bins + fused log_softmax cross-entropy."""

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        flat, y, scale = self._flat(logits, target)
        return self._dense(flat, y, scale)


class HLGaussWindowProto(_UniformHLGaussBase):
    """Window of ``2 ceil(6 sigma / w) + 1`` bins around each target + fused cross-entropy."""

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        flat, y, scale = self._flat(logits, target)
        if self.k >= self.K:
            return self._dense(flat, y, scale)
        return self._window(flat, y, scale)


class HLGaussWindowGatherProto(HLGaussWindowProto):
    """:class:`HLGaussWindowProto` reading the window with ``unfold(1, k, 1).gather``."""

    window_mode = "unfold_gather"


class HLGaussWindowLeanProto(HLGaussWindowProto):
    """:class:`HLGaussWindowProto` reading the window from the logits before ``log_softmax``."""

    window_mode = "lean"


class HLGaussWindowCopyProto(HLGaussWindowProto):
    """:class:`HLGaussWindowProto` whose backward writes the window with ``index_copy_``."""

    window_mode = "index_select_copy"


class HLGaussDenseNativeProto(_UniformHLGaussBase):
    """Dense erf target + ``dot(log_softmax(l), -p / N)`` with native autograd only."""

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        flat, y, scale = self._flat(logits, target)
        return self._dense_native(flat, y, scale)


class HLGaussAuto(_UniformHLGaussBase):
    """Dense native below ``DENSE_MAX_LOGITS`` logits, window above (a shape-only branch).

    The window is read from the logits before ``log_softmax`` (``"lean"``): the same speed as
    reading it from the log-probs within noise, and the only variant that stays under 1.5x the
    logits in peak memory at K = 51.
    """

    window_mode = "lean"

    def __init__(self, *args, dense_max_logits: int = DENSE_MAX_LOGITS, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.dense_max_logits = dense_max_logits

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        flat, y, scale = self._flat(logits, target)
        if flat.numel() <= self.dense_max_logits:
            return self._dense_native(flat, y, scale)
        if self.k >= self.K:
            return self._dense(flat, y, scale)
        return self._window(flat, y, scale)


class TwoHotProto(nn.Module):
    """Two-Hot on uniform atoms: the two weights are a window of 2 adjacent columns.

    Above ``dense_max_logits`` it goes through the window cross-entropy (``index_select``
    read, in-place softmax backward); below, a dense scatter target and native autograd.
    """

    def __init__(
        self,
        min_value: float,
        max_value: float,
        num_bins: int,
        reduction: str = "mean",
        validate_args: bool = True,
        dense_max_logits: int = DENSE_MAX_LOGITS,
    ) -> None:
        super().__init__()
        if reduction not in ("mean", "sum"):
            raise ValueError("prototype supports reduction 'mean' or 'sum'")
        self.dense_max_logits = dense_max_logits
        self.lo, self.hi, self.K = float(min_value), float(max_value), num_bins
        self.dz = (max_value - min_value) / (num_bins - 1)
        self.reduction = reduction
        self.validate_args = validate_args
        self.register_buffer("pair", torch.arange(2), persistent=False)

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        k = logits.shape[-1]
        if target.shape != logits.shape[:-1]:
            target = target.reshape(logits.shape[:-1])
        if self.validate_args and bool(torch.isnan(target).any()):
            raise ValueError("target contains NaN")
        flat = logits.reshape(-1, k)
        scale = 1.0 / flat.shape[0] if self.reduction == "mean" else 1.0
        y = target.detach().reshape(-1).to(flat.dtype)
        pos = y.sub(self.lo).mul_(1.0 / self.dz).clamp_(0, k - 1)
        lower = pos.floor().clamp_(max=k - 2)
        frac = pos.sub_(lower).unsqueeze(1)  # (N, 1) weight of the upper atom
        # nw = -scale * [1 - frac, frac]
        nw = (
            torch.cat((frac - 1.0, frac.neg()), 1).mul_(scale)
            if scale != 1.0
            else torch.cat((frac - 1.0, frac.neg()), 1)
        )
        if flat.numel() <= self.dense_max_logits:
            index = lower.long().unsqueeze(1) + self.pair
            p = torch.zeros_like(flat).scatter_(1, index, nw)
            return torch.dot(torch.log_softmax(flat, -1).view(-1), p.view(-1))
        return _WindowLogSoftmaxCE.apply(flat, lower.long(), nw, scale, "lean")
