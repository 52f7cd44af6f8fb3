"""Finds, loads and binds the kernels' shared library, once, on the first call that needs it.

Nothing happens at import: the first eligible loss call (CPU float32/float64, kernels
enabled, not tracing), :func:`available` or :func:`info` loads the best usable build and
chooses its threads (:mod:`._threads`).
"""

from __future__ import annotations

import ctypes
import os
import struct
import sys
import threading
import warnings
from pathlib import Path
from typing import Any

import torch

from . import _threads
from ._abi import ABI_VERSION, SUFFIXES, TYPED_SIGNATURES, bind
from ._env import env_switch

_DIR = Path(__file__).resolve().parent
#: builds by x86-64 level, best first: (file suffix, the ``hlg_cpu_level()`` it needs)
_LEVELS = (("v4", 4), ("v3", 3), ("base", 0))

#: per dtype, the entry points by name (see kernels.c); filled when the kernels load
KERNELS: dict[torch.dtype, dict[str, Any]] = {}
# what loading found: the library (None until loaded or when unusable) and its description
_state: dict[str, Any] = {
    "loaded": False,  # whether loading was attempted
    "lib": None,
    "enabled": True,
    "info": {"available": False, "library": None, "lanes": None, "reason": "", "threads": None},
}
_lock = threading.Lock()


def _max_level() -> tuple[int, str]:
    """The best x86-64 build allowed by ``HLGAUSS_NATIVE_LEVEL`` (``base``/``v3``/``v4``)."""
    value = os.environ.get("HLGAUSS_NATIVE_LEVEL", "").strip().lower()
    names = {name: need for name, need in _LEVELS}
    if value in ("", "auto"):
        return 4, ""
    if value in names:
        return names[value], f"HLGAUSS_NATIVE_LEVEL={value}"
    warnings.warn(
        f"HLGAUSS_NATIVE_LEVEL={os.environ['HLGAUSS_NATIVE_LEVEL']!r} is not one of auto, "
        f"{', '.join(names)}; loading the best build the CPU supports",
        RuntimeWarning,
        stacklevel=5,
    )
    return 4, ""


_PT_LOAD = 1


def _check_elf(path: Path) -> None:
    """Raises ``OSError`` unless ``path`` is a whole ELF file: every byte it maps is there.

    ``dlopen`` maps a file's segments without comparing them with the file's size, and reading
    a page past the end of a truncated file kills the process with ``SIGBUS`` instead of
    raising, so the headers are checked first: the ELF magic, and the program headers, the
    section headers and every loadable segment inside the file.
    """
    data = path.read_bytes()
    size = len(data)
    if size < 64 or data[:4] != b"\x7fELF":
        raise OSError(f"not a shared library ({size} bytes, no ELF header)")
    if data[4] != 2:  # the builds are 64-bit
        raise OSError("not a 64-bit ELF file")
    order = "<" if data[5] == 1 else ">"
    phoff, shoff = struct.unpack_from(order + "QQ", data, 32)
    phentsize, phnum, shentsize, shnum = struct.unpack_from(order + "HHHH", data, 54)
    ends = {
        "program headers": phoff + phentsize * phnum,
        "section headers": shoff + shentsize * shnum,
    }
    if ends["program headers"] <= size:
        for i in range(phnum):
            kind, _, offset, _, _, filesz = struct.unpack_from(
                order + "IIQQQQ", data, phoff + i * phentsize
            )
            if kind == _PT_LOAD:
                ends[f"segment {i}"] = max(ends.get(f"segment {i}", 0), offset + filesz)
    short = {what: end for what, end in ends.items() if end > size}
    if short:
        what, end = max(short.items(), key=lambda item: item[1])
        raise OSError(f"truncated file ({size} bytes; its {what} end at byte {end})")


def _open(path: Path) -> Any:
    """Loads one build and binds its entry points; raises ``OSError`` if it cannot be used.

    On Linux the file is checked (:func:`_check_elf`) before anything maps it.
    """
    if sys.platform.startswith("linux"):
        _check_elf(path)
    try:
        lib = ctypes.CDLL(str(path))
        lib.hlg_abi_version.restype = ctypes.c_int
        abi = int(lib.hlg_abi_version())
        if abi != ABI_VERSION:
            raise OSError(f"stale build (ABI {abi}, expected {ABI_VERSION}): rebuild it")
        bind(lib)
    except AttributeError as e:  # a build of other sources
        raise OSError(f"missing entry point ({e})") from e
    return lib


def _find() -> tuple[Any, dict[str, Any]]:
    """Loads the best usable build: the CPU's level (capped by ``HLGAUSS_NATIVE_LEVEL``) first.

    A build that fails to load (a broken or stale file) is skipped for the next one down, so
    only an unusable baseline build leaves the pure-PyTorch path; the reason names each file.
    """
    info: dict[str, Any] = dict(_state["info"])
    if not env_switch("HLGAUSS_NATIVE"):
        info["reason"] = f"disabled by HLGAUSS_NATIVE={os.environ['HLGAUSS_NATIVE'].strip()}"
        return None, info
    base = _DIR / "_kernels_base.so"
    if not base.exists():
        not_built = _DIR / "_not_built.txt"  # written into a wheel built without them
        info["reason"] = (
            not_built.read_text().strip()
            if not_built.exists()
            else "not built (no C compiler when the package was installed, or "
            "HLGAUSS_NO_NATIVE=1); run `python hatch_build.py` in a source checkout to build them"
        )
        return None, info
    try:
        lib = _open(base)
    except OSError as e:
        info["reason"] = f"failed to load {base.name}: {e}"
        return None, info
    level = int(lib.hlg_cpu_level())
    cap, why = _max_level()
    skipped = [f"{why} caps the build"] if why else []
    for name, need in _LEVELS[:-1]:
        path = _DIR / f"_kernels_{name}.so"
        if need > min(level, cap) or not path.exists():
            continue
        try:
            lib = _open(path)
            break
        except OSError as e:
            skipped.append(f"{path.name} skipped: {e}")
    note = f" ({'; '.join(skipped)})" if skipped else ""
    info.update(available=True, library=lib._name, lanes=int(lib.hlg_lanes()))
    info["reason"] = f"loaded{note}"
    return lib, info


def _load() -> bool:
    with _lock:
        if not _state["loaded"]:
            lib, info = _find()
            if lib is not None:
                info["threads"] = _threads.configure(lib)
                for dtype, suffix in ((torch.float32, SUFFIXES["float32"]),
                                      (torch.float64, SUFFIXES["float64"])):  # fmt: skip
                    KERNELS[dtype] = {
                        n: getattr(lib, f"hlg_{n}_{suffix}") for n in TYPED_SIGNATURES
                    }
            _state.update(lib=lib, info=info, loaded=True)
    return _state["lib"] is not None


def ready() -> bool:
    """Whether the kernels are loaded (loading them on the first call)."""
    if _state["loaded"]:
        return _state["lib"] is not None
    return _load()


def active() -> bool:
    """Whether the kernels are enabled and loaded, loading them on the first call.

    The one query of the native package on every eligible call's path.
    """
    state = _state
    if not state["enabled"]:
        return False
    if state["loaded"]:
        return state["lib"] is not None
    return _load()


def enabled() -> bool:
    """The :func:`set_enabled` switch (without loading anything)."""
    return bool(_state["enabled"])


def library() -> Any:
    """The loaded ``ctypes`` library, or ``None`` (loading it on the first call)."""
    ready()
    return _state["lib"]


def available() -> bool:
    """Whether the native kernels are loaded (they are then used wherever they apply).

    The first call loads them.
    """
    return ready()


def set_enabled(enabled: bool) -> bool:
    """Turns the native path on or off for this process; returns the previous setting.

    For comparisons and for ruling the kernels out when debugging: both paths compute the
    same losses. ``HLGAUSS_NATIVE=0`` in the environment keeps them from loading at all.

    Examples:
        >>> from hlgauss_torch import native
        >>> previous = native.set_enabled(False)
        >>> _ = native.set_enabled(previous)
    """
    previous = bool(_state["enabled"])
    _state["enabled"] = bool(enabled)
    return previous


def info() -> dict[str, Any]:
    """Which path the losses take, and what was loaded (loading the kernels if not yet).

    ``path`` is ``"native"`` when CPU float32/float64 losses run in the kernels, else
    ``"pytorch"``, and ``why`` says why in words. The rest: whether the kernels are
    ``available`` (loaded), the ``reason`` from loading them (a build that could not be
    used and was skipped for the baseline is named there), the ``library`` file loaded, its
    float32 vector ``lanes``, ``threads`` (``"openmp"`` when rows are split over torch's
    OpenMP threads, ``"pthreads"`` when over threads started per call, ``None`` when not
    loaded) and ``enabled``, the :func:`set_enabled` switch (which has no effect without the
    kernels).

    Examples:
        >>> from hlgauss_torch import native
        >>> native.info()["path"] in ("native", "pytorch")
        True
    """
    loaded = ready()
    state = dict(_state["info"], threads=_threads.mode() if loaded else None)
    is_on = enabled()
    if not loaded:
        path, why = "pytorch", f"the native kernels are not loaded: {state['reason']}"
    elif not is_on:
        path, why = "pytorch", "the native kernels are turned off by native.set_enabled(False)"
    else:
        path, why = (
            "native",
            (
                "CPU float32/float64 losses run in the native kernels (GPU tensors, other dtypes, "
                "torch.compile, torch.jit.trace and torch.func transforms use PyTorch)"
            ),
        )
    return dict(state, enabled=is_on, path=path, why=why)
