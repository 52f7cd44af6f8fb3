"""The one place that picks the implementation of a call: the native kernels or PyTorch ops.

:func:`pick` decides from the call's device, compute dtype and size (logits, rows x bins),
the tracing / ``torch.func`` / forward-AD / ``torch.compile`` state, the
:func:`hlgauss_torch.native.set_enabled` switch and, for readouts, whether a gradient is
needed. The sizes come from one table, :data:`THRESHOLDS`; they change speed only, never
results (both paths compute the same losses). The first call that could use the kernels loads
them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from ._autograd import forward_ad_active, functorch_active, plain_ops
from .native import _loader, _threads
from .native._abi import MAX_ROW_WINDOW

#: Every size at which a call changes implementation, by name, in logits per call (rows x
#: bins). Setting one changes the choice of the next call (speed only, never results). The
#: kernels' thread grains are in :mod:`hlgauss_torch.native._threads`, and the widest
#: HL-Gauss window built inside a row (``MAX_ROW_WINDOW`` bins) is compiled into them.
#:
#: * ``DENSE_MAX_LOGITS``: up to this many logits the loss is dispatch-bound, so a dense target
#:   and PyTorch's own ``log_softmax`` autograd take the fewest ops; above it a window of bins
#:   per row wins on memory traffic.
#: * ``NATIVE_MIN_LOGITS``: a cross-entropy against given probabilities (or a PyTorch-built
#:   window) runs in the native fused kernel from this many logits; below it PyTorch's
#:   ``log_softmax`` autograd costs less.
#: * ``NATIVE_ROW_MAX_LOGITS``: with the kernels, HL-Gauss builds each row's target inside the
#:   row below this many logits (for windows up to ``MAX_ROW_WINDOW`` bins); from it, its
#:   window edges in a first pass and PyTorch's vectorised ``erf`` over all of them. Two-Hot
#:   always builds its pair in the row.
#: * ``NATIVE_EXPECTED_MIN_LOGITS``: :func:`~hlgauss_torch.functional.value_from_logits` without a
#:   gradient runs in the native kernel from this many logits (below it the call's fixed cost
#:   is the whole time).
#:
#: Why each path is kept: its time over the next-simplest path's, forward + backward in
#: float32 on one CPU thread, the paths alternated in one process (a shared 2-core machine,
#: so only ratios well away from 1 are read; shapes are rows x bins):
#:
#: * native kernels (target built in the rows) over PyTorch's dense path: HL-Gauss 0.54 at
#:   32 x 51, 0.47 at 256 x 51, 0.20 at 4096 x 101; Two-Hot 0.35, 0.34, 0.21.
#: * HL-Gauss's window-edges kernel over the row kernel, from ``NATIVE_ROW_MAX_LOGITS``: 0.77
#:   at 18432 x 51, 0.84 at 65536 x 101 (and the row kernel's 0.81 of it at 4096 x 101).
#: * PyTorch's window of bins over its dense target (the path without kernels: GPUs,
#:   ``set_enabled(False)``), above ``DENSE_MAX_LOGITS``: HL-Gauss 0.53 at 4096 x 101, 0.50
#:   at 18432 x 51, 0.37 at 65536 x 101 (dense wins below it: 1.26 at 256 x 51).
#: * the native cross-entropy against given probabilities (C51) over PyTorch's, from
#:   ``NATIVE_MIN_LOGITS``: 0.36 at 18432 x 51, 0.46-0.50 at 4096 x 101, 0.30 at 65536 x 101;
#:   against HL-Gauss's truncated target built in PyTorch: 0.77 at 4096 x 101, 0.79 at
#:   18432 x 51, 0.73 at 65536 x 101.
#: * ``value_from_logits`` in the kernel over softmax + matmul, without a gradient: 0.53 at
#:   4096 x 101 and 65536 x 101, 0.73 at 18432 x 51.
#:
#: ``PLAIN_WINDOW`` is kept for correctness, not speed: the tracers and ``torch.func``
#: transforms cannot run the custom autograd Function.
THRESHOLDS: dict[str, int] = {
    "DENSE_MAX_LOGITS": 64 * 1024,
    "NATIVE_MIN_LOGITS": 16 * 1024,
    "NATIVE_ROW_MAX_LOGITS": 1 << 19,
    "NATIVE_EXPECTED_MIN_LOGITS": 1 << 12,
}

# The paths pick() returns. NATIVE_ROWS / NATIVE_EDGES: the whole loss in the kernels, the
# target built in each row, or window edges first (HL-Gauss clip, Two-Hot); NATIVE_DENSE /
# NATIVE_WINDOW: a target built in PyTorch, the cross-entropy in the kernel; DENSE: a dense
# target and log_softmax autograd; WINDOW: a window of bins per row in the fused autograd
# Function, PLAIN_WINDOW the same in plain ops (tracers and transforms); NATIVE / PYTORCH: the
# readouts and the projection.
NATIVE_ROWS, NATIVE_EDGES = "native_rows", "native_edges"
NATIVE_DENSE, NATIVE_WINDOW = "native_dense", "native_window"
DENSE, WINDOW, PLAIN_WINDOW = "dense", "window", "plain_window"
NATIVE, PYTORCH = "native", "pytorch"
#: the paths that build the target without a window
DENSE_PATHS = frozenset((NATIVE_DENSE, DENSE))

_NATIVE_DTYPES = (torch.float32, torch.float64)


def native_usable(device_type: str, dtype: torch.dtype) -> bool:
    """Whether the kernels apply to compute-dtype tensors of this device and dtype now.

    Never on other devices or dtypes, under ``torch.compile``, while ``torch.jit.trace``
    records (it would record the kernel's output as a constant), under ``torch.func``
    transforms or with a forward-AD level open. The first call that passes the cheap checks
    loads the kernels.
    """
    return (
        device_type == "cpu"
        and dtype in _NATIVE_DTYPES
        and not torch.compiler.is_compiling()
        and not torch.jit.is_tracing()  # a trace would record the kernel's output as garbage
        and not functorch_active()
        and not forward_ad_active()
        and _loader.active()
    )


def pick(
    op: str,
    device_type: str,
    dtype: torch.dtype,
    numel: int,
    window: int = 0,
    requires_grad: bool = False,
) -> str:
    """The implementation of one call.

    Args:
        op: ``"hl_gauss"`` (clipped targets), ``"hl_gauss_truncate"``, ``"two_hot"``,
            ``"probs"`` (a cross-entropy against given probabilities), ``"expected_value"``,
            ``"balanced_expected_value"`` (the readout summed in mirrored pairs, for
            non-uniform supports) or ``"projection"``.
        device_type: The logits' (or probabilities') device type.
        dtype: The compute dtype.
        numel: Logits in the call (rows x bins).
        window: HL-Gauss bins per row.
        requires_grad: Whether a readout's input requires a gradient (with grad mode on, the
            readout must then be differentiable).

    Returns:
        One of the path names above.
    """
    t = THRESHOLDS
    if op == "balanced_expected_value":
        return PYTORCH  # the kernel sums left to right; the paired sum is PyTorch's
    if op == "expected_value":
        if numel < t["NATIVE_EXPECTED_MIN_LOGITS"]:
            return PYTORCH
        if requires_grad and torch.is_grad_enabled():
            return PYTORCH
        return NATIVE if native_usable(device_type, dtype) else PYTORCH
    native_ok = native_usable(device_type, dtype)
    if op == "projection":
        return NATIVE if native_ok else PYTORCH
    if native_ok and op == "two_hot":
        return NATIVE_ROWS
    if native_ok and op == "hl_gauss":
        rows = numel < t["NATIVE_ROW_MAX_LOGITS"] and window <= MAX_ROW_WINDOW
        return NATIVE_ROWS if rows else NATIVE_EDGES
    dense = op == "probs" or numel <= t["DENSE_MAX_LOGITS"]
    if native_ok and numel >= t["NATIVE_MIN_LOGITS"]:
        return NATIVE_DENSE if dense else NATIVE_WINDOW
    if dense:
        return DENSE
    return PLAIN_WINDOW if plain_ops() else WINDOW


#: Threshold settings that force one layout at every size, for :func:`force`.
_FORCED: dict[str, dict[str, int]] = {
    # dense targets; with the kernels, HL-Gauss and Two-Hot build them in the rows
    "dense": {"DENSE_MAX_LOGITS": 1 << 62, "NATIVE_MIN_LOGITS": 1 << 62,
              "NATIVE_ROW_MAX_LOGITS": 1 << 62},
    # windows of bins; with the kernels, HL-Gauss takes its window-edges path
    "window": {"DENSE_MAX_LOGITS": 0, "NATIVE_MIN_LOGITS": 1, "NATIVE_ROW_MAX_LOGITS": 1},
    # with the kernels, HL-Gauss's window-edges path (the rest as by default)
    "native_edges": {"NATIVE_ROW_MAX_LOGITS": 0},
    "default": {},
}  # fmt: skip


@contextlib.contextmanager
def force(
    layout: str = "default", *, native: bool | None = None, threads: str | None = None
) -> Iterator[None]:
    """Forces an implementation for the calls inside it (tests, benchmarks).

    Args:
        layout: ``"dense"``, ``"window"``, ``"native_edges"`` or ``"default"``: the layout at
            every size (from :data:`THRESHOLDS` overrides).
        native: ``True`` / ``False`` turns the kernels on / off
            (:func:`hlgauss_torch.native.set_enabled`); ``None`` leaves the switch as it is.
        threads: ``"openmp"`` or ``"pthreads"``: how the kernels split rows over threads (the
            kernels must be loaded); ``None`` leaves it as it is.

    Everything is restored on exit. Usable as a decorator.
    """
    overrides = _FORCED[layout]
    saved = {name: THRESHOLDS[name] for name in overrides}
    with contextlib.ExitStack() as restore:
        THRESHOLDS.update(overrides)
        restore.callback(THRESHOLDS.update, saved)
        if native is not None:
            restore.callback(_loader.set_enabled, _loader.set_enabled(native))
        if threads is not None:
            restore.callback(_threads.set_mode, _threads.set_mode(threads))
        yield
