"""The kernels' binary interface: the ABI version and every entry point's C signature.

The one Python copy of ``kernels.c``'s prototypes; ``tests/native/test_native_abi.py`` parses
the C source and fails when the two disagree (a wrong arity or type through ``ctypes`` is undefined
behaviour, not an error). Bump :data:`ABI_VERSION` together with ``hlg_abi_version()`` in
``kernels.c`` whenever a signature changes: a stale build then refuses to load.
"""

from __future__ import annotations

import ctypes
from typing import Any

ABI_VERSION = 15

P = ctypes.c_void_p
I64 = ctypes.c_int64
INT = ctypes.c_int
F64 = ctypes.c_double

#: entry points defined once per dtype, ``hlg_<name>_f32`` and ``hlg_<name>_f64``:
#: (return type, argument types); the last argument of each is its number of threads
TYPED_SIGNATURES: dict[str, tuple[Any, list[Any]]] = {
    # logits, n, K, start, tgt, k, kind, rowf, scale, rows, grad, threads
    "ce_forward": (F64, [P, I64, I64, P, P, I64, INT, P, F64, P, P, INT]),
    # logits, n, K, kind, y, support, window, c, uniform, lo, inv_width, rowf, scale, rows,
    # grad, nans, threads
    "ce_targets": (
        F64,
        [P, I64, I64, INT, P, P, I64, F64, INT, F64, F64, P, F64, P, P, P, INT],
    ),
    # y, n, edges, K, window, c, uniform, lo, inv_width, start, x, threads
    "gauss_edges": (I64, [P, I64, P, I64, I64, F64, INT, F64, F64, P, P, INT]),
    # q, n, K, r, gamma, gamma_per_row, done, z, out, threads
    "c51_project": (None, [P, I64, I64, P, P, INT, P, P, P, INT]),
    # logits, n, K, centres, out, threads
    "expected_value": (None, [P, I64, I64, P, P, INT]),
}
#: entry points defined once: (return type, argument types)
SIGNATURES: dict[str, tuple[Any, list[Any]]] = {
    "hlg_abi_version": (INT, []),
    "hlg_cpu_level": (INT, []),
    "hlg_lanes": (INT, []),
    "hlg_set_openmp": (INT, [P, P, P]),  # GOMP_parallel, omp_get_thread_num, _num_threads
    "hlg_erf_f32": (None, [P, I64, P]),
}
SUFFIXES = {"float32": "f32", "float64": "f64"}

# the target kinds of hlg_ce_forward / hlg_ce_targets (HLG_TARGET_* in kernels.c)
TARGET_WEIGHTS, TARGET_ERF, TARGET_GAUSS, TARGET_TWO_HOT, TARGET_PROBS = 0, 1, 2, 3, 4
#: The most bins per row of a target built inside the cross-entropy (``HLG_MAX_WINDOW``).
MAX_ROW_WINDOW = 256


def bind(lib: Any) -> None:
    """Sets every entry point's ``restype``/``argtypes``; ``AttributeError`` if one is missing."""
    for name, (restype, argtypes) in SIGNATURES.items():
        f = getattr(lib, name)
        f.restype, f.argtypes = restype, argtypes
    for suffix in SUFFIXES.values():
        for name, (restype, argtypes) in TYPED_SIGNATURES.items():
            f = getattr(lib, f"hlg_{name}_{suffix}")
            f.restype, f.argtypes = restype, argtypes
