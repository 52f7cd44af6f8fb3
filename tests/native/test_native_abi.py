"""The Python side of the kernels agrees with ``kernels.c``, and importing loads nothing.

The entry points' signatures and the ABI version are written once in Python
(``hlgauss_torch/native/_abi.py``); these tests parse the C prototypes and fail when the two
disagree in name, arity or type, since a mismatch through ``ctypes`` is undefined behaviour.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from hlgauss_torch.native import _abi

SOURCE = Path(_abi.__file__).with_name("kernels.c")
C_TYPES: dict[str, Any] = {
    "void": None,
    "int": ctypes.c_int,
    "int64_t": ctypes.c_int64,
    "double": ctypes.c_double,
}
PROTOTYPE = re.compile(r"HLG_API\s+(\w+)\s+(hlg_\w+?)(_##SUF)?\s*\(([^)]*)\)")


def _c_type(declaration: str) -> Any:
    """The ``ctypes`` type of one C parameter (``const T *logits``, ``int64_t n``)."""
    if "*" in declaration:
        return ctypes.c_void_p
    words = declaration.replace("const ", "").split()
    return C_TYPES[words[0]]


def _c_prototypes() -> dict[str, tuple[Any, list[Any]]]:
    """Every exported entry point in kernels.c: name (``_##SUF`` dropped) -> (return, args)."""
    text = SOURCE.read_text().replace("\\\n", " ")
    found = {}
    for ret, name, typed, params in PROTOTYPE.findall(text):
        params = " ".join(params.split())
        args = [] if params in ("", "void") else [_c_type(p) for p in params.split(",")]
        found[name.removeprefix("hlg_") if typed else name] = (C_TYPES[ret], args)
    return found


def test_python_signatures_match_the_c_prototypes() -> None:
    c = _c_prototypes()
    python = {**_abi.SIGNATURES, **_abi.TYPED_SIGNATURES}
    assert set(c) == set(python), f"only in C: {set(c) - set(python)}, only in Python: " + str(
        set(python) - set(c)
    )
    for name, (restype, argtypes) in python.items():
        c_restype, c_argtypes = c[name]
        assert restype == c_restype, (name, restype, c_restype)
        assert len(argtypes) == len(c_argtypes), (name, len(argtypes), len(c_argtypes))
        assert argtypes == c_argtypes, (name, argtypes, c_argtypes)


def test_the_parser_sees_every_exported_entry_point() -> None:
    # each HLG_API definition is parsed (a prototype the regex misses would go unchecked)
    text = SOURCE.read_text()
    assert len(_c_prototypes()) == len(re.findall(r"HLG_API\s+\w+\s+hlg_", text))


def test_abi_version_matches_kernels_c() -> None:
    (number,) = re.findall(r"hlg_abi_version\(void\)\s*\{\s*return\s+(\d+);", SOURCE.read_text())
    assert int(number) == _abi.ABI_VERSION


def test_constants_match_kernels_c() -> None:
    text = SOURCE.read_text()
    defines = dict(re.findall(r"#define (HLG_TARGET_\w+|HLG_MAX_WINDOW) (\d+)", text))
    assert int(defines["HLG_MAX_WINDOW"]) == _abi.MAX_ROW_WINDOW
    for kind in ("WEIGHTS", "ERF", "GAUSS", "TWO_HOT", "PROBS"):
        assert int(defines[f"HLG_TARGET_{kind}"]) == getattr(_abi, f"TARGET_{kind}")


IMPORT_CHECK = """
import ctypes, json, os, sys
registered = []
register = os.register_at_fork
def spy_fork(**hooks):
    registered.extend(f for f in hooks.values() if "hlgauss" in str(f.__module__))
    register(**hooks)
os.register_at_fork = spy_fork
looked_up = []
original = ctypes.CDLL.__getattr__
def spy(self, name):
    looked_up.append(name)
    return original(self, name)
ctypes.CDLL.__getattr__ = spy
import hlgauss_torch
from hlgauss_torch import HLGaussLoss, native
from hlgauss_torch.native import _loader
HLGaussLoss(-1.0, 1.0, 11)  # a module built on the CPU loads nothing either
before = {
    "loaded": _loader._state["loaded"],
    "so": [m for m in open("/proc/self/maps").read().split() if "_kernels_" in m],
    "fork_hooks": len(registered),
    "gomp": [n for n in looked_up if "GOMP" in n or n.startswith("omp_")],
}
import torch
HLGaussLoss(-1.0, 1.0, 11)(torch.zeros(4, 11), torch.zeros(4))  # the first eligible call
after = {"loaded": _loader._state["loaded"], "available": native.available()}
print(json.dumps({"before": before, "after": after, "fork_hooks": len(registered)}))
"""


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")
def test_import_loads_nothing_until_the_first_eligible_call() -> None:
    out = subprocess.run(
        [sys.executable, "-c", IMPORT_CHECK],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout
    result = json.loads(out.splitlines()[-1])
    assert result["before"] == {"loaded": False, "so": [], "fork_hooks": 0, "gomp": []}
    assert result["after"]["loaded"] is True
    if result["after"]["available"]:
        assert result["fork_hooks"] == 1  # registered with the kernels, once


FORK_BEFORE_LOAD = """
import os, torch
from hlgauss_torch import HLGaussLoss, native
torch.zeros(1 << 20).sum()  # the parent's OpenMP team runs; the kernels are not loaded yet
pid = os.fork()
if pid == 0:
    HLGaussLoss(-1.0, 1.0, 11)(torch.zeros(4, 11), torch.zeros(4))  # loads in the child
    os._exit(0 if native.info()["threads"] == "pthreads" else 3)
print(os.waitpid(pid, 0)[1])
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork()")
def test_a_child_forked_before_loading_starts_its_own_threads() -> None:
    out = subprocess.run(
        [sys.executable, "-c", FORK_BEFORE_LOAD], capture_output=True, text=True, timeout=120
    )
    assert out.stdout.split()[-1] == "0", out.stdout + out.stderr
