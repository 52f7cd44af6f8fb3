"""Optional native CPU kernels for the losses.

On CPU float32/float64 tensors the losses' target constructions and their cross-entropy
``CE_n = -sum_j p_nj log_softmax(l_n)_j`` run in small C kernels:

* One kernel reads each row of logits once: the max, the exponentials (kept in the gradient
  buffer), the loss and, when the logits need a gradient, ``softmax(l_n) - p_n`` for an
  upstream gradient of 1; the backward only scales it. The gradient is the only ``(N, K)``
  buffer.
* HL-Gauss (clipped) and Two-Hot targets are built inside that pass, row by row from the raw
  targets, counting NaN targets on the way (so the default NaN check costs no extra pass): the
  whole loss is one kernel call. From ``NATIVE_ROW_MAX_LOGITS`` logits HL-Gauss instead
  builds its window edges in a first kernel and takes PyTorch's ``erf`` over them all at once,
  which is faster at that size. C51's projection walks the atoms once per row.
* Cross-entropies against given probabilities use the kernel from ``NATIVE_MIN_LOGITS``
  logits; below it PyTorch's own ``log_softmax`` autograd costs less. (Both sizes are in
  :data:`hlgauss_torch._backend.THRESHOLDS`, which picks the path of every call.)

The native losses are twice differentiable: under ``create_graph=True`` the backward returns
the kernel's gradient as a function of the saved logits (through PyTorch's ``softmax``), so
Hessian-vector products, gradient penalties and meta-gradients are exact. Where no graph is
built (``torch.no_grad()``, ``torch.inference_mode()``, logits without ``requires_grad``) no
gradient is computed.

Results agree with the pure-PyTorch path to float32 rounding (the test suite runs the loss
tests on both paths against the same float64 references). The kernels are compiled at install
time (``hatch_build.py``, once per x86-64 level) and loaded with ``ctypes`` (``_loader.py``;
the entry points' C signatures and the ABI version are in ``_abi.py``, the threads in
``_threads.py``, the calls and autograd Functions in ``_ops.py``, which only
``hlgauss_torch._cross_entropy`` calls); when they are missing (no
C compiler at install, an unsupported platform) or disabled with the environment variable
``HLGAUSS_NATIVE=0`` or :func:`set_enabled`, every loss uses the pure-PyTorch path.
They are never used on other devices, for other dtypes, under ``torch.compile``, while
``torch.jit.trace`` records or under ``torch.func`` transforms. Rows are split over threads
only from ``OPENMP_GRAIN_LOGITS`` logits per thread, on torch's own OpenMP threads (or,
without a shared OpenMP runtime, with ``HLGAUSS_NATIVE_OPENMP=0`` or in a forked child, from
``PTHREAD_MIN_LOGITS`` logits on threads started per call). :func:`info` says which path
is active and why.

Nothing is loaded at import: the first call that could use the kernels (or :func:`available`,
:func:`info`) loads them, finds torch's OpenMP runtime and registers the fork hook.

Environment variables, read when the kernels load (``1``/``true``/``yes``/``on`` or
``0``/``false``/``no``/``off``): ``HLGAUSS_NATIVE=0`` keeps the kernels from loading;
``HLGAUSS_NATIVE_OPENMP=0`` keeps them off torch's OpenMP team; ``HLGAUSS_NATIVE_LEVEL=base``
(or ``v3``) loads at most that x86-64 build, e.g. to rule out the AVX2/AVX-512 builds. A
build that cannot be used (a broken or stale file) is skipped for the next one down, down to
the baseline build.

Examples:
    >>> from hlgauss_torch import native
    >>> sorted(native.info())
    ['available', 'enabled', 'lanes', 'library', 'path', 'reason', 'threads', 'why']
"""

from __future__ import annotations

from ._loader import available, info, set_enabled

__all__ = ["available", "info", "set_enabled"]
