"""Optional native CPU kernels for the fused cross-entropy (issue 4).

The losses' last step, ``CE_n = -sum_j p_nj log_softmax(l_n)_j`` with a target given in a
window of bins (HL-Gauss, Two-Hot) or dense (C51, small batches), runs as one C kernel per
direction on CPU float32/float64 tensors: the forward stores two numbers per row, the
backward writes ``g_n (W_n softmax(l_n) - p_n)`` straight into the gradient. Compared with the
pure-PyTorch path this saves the ``(N, K)`` log-probability buffer and several passes over the
logits. Results agree with it to float32 rounding (the tests compare both paths).

The kernels are compiled at install time (``hatch_build.py``) and loaded with ``ctypes``; when
they are missing (no C compiler at install, an unsupported platform) or disabled with the
environment variable ``HLGAUSS_NATIVE=0``, every loss uses the pure-PyTorch path. The native
path is never used on other devices, for other dtypes, under ``torch.compile`` tracing or under
``torch.func`` transforms. :func:`info` says which path is active and why.

Examples:
    >>> from hlgauss_torch import native
    >>> sorted(native.info())
    ['available', 'enabled', 'lanes', 'library', 'reason']
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

__all__ = ["available", "info", "set_enabled"]

_ABI_VERSION = 2
_DIR = Path(__file__).resolve().parent
#: Logits (rows x bins) from which the kernels split rows over ``torch.get_num_threads()``
#: threads; below it starting threads costs more than it saves.
PARALLEL_MIN_LOGITS = 1 << 17

_P = ctypes.c_void_p
_I64 = ctypes.c_int64
_INT = ctypes.c_int
_FWD_ARGS = [_P, _I64, _I64, _P, _P, _I64, _P, _P, _INT]
_BWD_ARGS = [_P, _I64, _I64, _P, _P, _I64, _P, _P, _I64, _P, _INT]


def _load() -> tuple[Any, dict[str, Any]]:
    state: dict[str, Any] = {"available": False, "library": None, "lanes": None, "reason": ""}
    if os.environ.get("HLGAUSS_NATIVE", "1").strip() == "0":
        state["reason"] = "disabled by HLGAUSS_NATIVE=0"
        return None, state
    base = _DIR / "_kernels_base.so"
    if not base.exists():
        state["reason"] = (
            "not built (no C compiler when the package was installed, or HLGAUSS_NO_NATIVE=1); "
            "run `python hatch_build.py` in a source checkout to build them"
        )
        return None, state
    try:
        lib = ctypes.CDLL(str(base))
        level = int(lib.hlg_cpu_level())
        for name, need in (("v4", 4), ("v3", 3)):
            path = _DIR / f"_kernels_{name}.so"
            if level >= need and path.exists():
                lib = ctypes.CDLL(str(path))
                break
        abi = int(lib.hlg_abi_version())
        if abi != _ABI_VERSION:
            state["reason"] = f"stale build (ABI {abi}, expected {_ABI_VERSION}): rebuild it"
            return None, state
        for suffix in ("f32", "f64"):
            fwd = getattr(lib, f"hlg_ce_forward_{suffix}")
            fwd.restype, fwd.argtypes = ctypes.c_double, _FWD_ARGS
            bwd = getattr(lib, f"hlg_ce_backward_{suffix}")
            bwd.restype, bwd.argtypes = None, _BWD_ARGS
    except (OSError, AttributeError) as e:  # pragma: no cover - a broken build
        state["reason"] = f"failed to load: {e}"
        return None, state
    state.update(available=True, library=lib._name, lanes=int(lib.hlg_lanes()), reason="loaded")
    return lib, state


_LIB, _STATE = _load()
_KERNELS = (
    {
        torch.float32: (_LIB.hlg_ce_forward_f32, _LIB.hlg_ce_backward_f32),
        torch.float64: (_LIB.hlg_ce_forward_f64, _LIB.hlg_ce_backward_f64),
    }
    if _LIB is not None
    else {}
)


_ENABLED = True


def available() -> bool:
    """Whether the native kernels are loaded (they are then used wherever they apply)."""
    return _LIB is not None


def set_enabled(enabled: bool) -> bool:
    """Turns the native path on or off for this process; returns the previous setting.

    For comparisons and for ruling the kernels out when debugging: both paths compute the
    same losses. ``HLGAUSS_NATIVE=0`` in the environment keeps them from loading at all.

    Examples:
        >>> from hlgauss_torch import native
        >>> previous = native.set_enabled(False)
        >>> _ = native.set_enabled(previous)
    """
    global _ENABLED
    previous, _ENABLED = _ENABLED, bool(enabled)
    return previous


def info() -> dict[str, Any]:
    """``available``, the ``library`` file loaded, its float32 vector ``lanes``, a ``reason``."""
    return dict(_STATE, enabled=_ENABLED)


def _functorch_active() -> bool:
    query = getattr(torch._C, "_are_functorch_transforms_active", None)
    return bool(query()) if query is not None else False


def usable(logits: Tensor) -> bool:
    """Whether the native path applies to these ``(N, K)`` compute-dtype logits."""
    return (
        _ENABLED
        and _LIB is not None
        and logits.device.type == "cpu"
        and logits.dtype in _KERNELS
        and not torch.compiler.is_compiling()
        and not _functorch_active()
    )


def _threads(numel: int) -> int:
    return torch.get_num_threads() if numel >= PARALLEL_MIN_LOGITS else 1


class _NativeCrossEntropy(torch.autograd.Function):
    """``sum_{n,j} nw[n, j] log_softmax(l_n)[start_n + j]`` (or one value per row), in C.

    ``nw (N, k)`` is the target window pre-scaled by the reduction's row factors and negated
    (``-r_n p_n``), ``start (N,)`` its first bin (``None``: dense, ``k = K``). The gradient is
    ``g_n (nw_n - W_n softmax(l_n))`` with ``W_n = sum_j nw[n, j]``. Saves the logits (no copy)
    and two numbers per row (max, log of the shifted sum), so a retained graph can be
    differentiated again.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, logits: Tensor, start: Tensor | None, nw: Tensor, per_row: bool
    ) -> Tensor:
        n, num_bins = logits.shape
        k = nw.shape[1]
        fwd = _KERNELS[logits.dtype][0]
        stats = torch.empty(n, 2, dtype=logits.dtype)  # row max and log of the shifted sum
        rows = torch.empty(n, dtype=logits.dtype) if per_row else None
        total = fwd(
            logits.data_ptr(),
            n,
            num_bins,
            None if start is None else start.data_ptr(),
            nw.data_ptr(),
            k,
            stats.data_ptr(),
            None if rows is None else rows.data_ptr(),
            _threads(logits.numel()),
        )
        ctx.save_for_backward(logits, start, nw, stats)
        ctx.per_row = per_row
        if rows is not None:
            return rows
        return torch.full((), total, dtype=logits.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor, None, None, None]:  # type: ignore[override]
        logits, start, nw, stats = ctx.saved_tensors
        n, num_bins = logits.shape
        g = g.to(logits.dtype).contiguous()
        grad = torch.empty_like(logits, memory_format=torch.contiguous_format)
        _KERNELS[logits.dtype][1](
            logits.data_ptr(),
            n,
            num_bins,
            None if start is None else start.data_ptr(),
            nw.data_ptr(),
            nw.shape[1],
            stats.data_ptr(),
            g.data_ptr(),
            int(ctx.per_row),
            grad.data_ptr(),
            _threads(logits.numel()),
        )
        return grad, None, None, None


def cross_entropy(logits: Tensor, start: Tensor | None, nw: Tensor, per_row: bool) -> Tensor:
    """The native fused cross-entropy; callers check :func:`usable` first.

    Args:
        logits: ``(N, K)`` CPU float32/float64 logits.
        start: ``(N,)`` int64 first bin of each row's window, or ``None`` for a dense target.
        nw: ``(N, k)`` negated, pre-scaled target window (``k = K`` when ``start`` is None).
        per_row: Return ``(N,)`` row values instead of their sum.
    """
    logits = logits.contiguous()
    nw = nw.to(logits.dtype).contiguous()
    if start is not None:
        start = start.to(torch.int64).contiguous()
    return _NativeCrossEntropy.apply(logits, start, nw, per_row)
