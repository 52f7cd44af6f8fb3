"""Helpers shared by the test folders (importable from each: ``tests/`` is on ``sys.path``
through ``tests/conftest.py``)."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import pytest
import torch
from torch.overrides import TorchFunctionMode

#: the repository's root folder
ROOT = Path(__file__).resolve().parents[1]

#: For a test in a module that runs on both backends (``loss_backend``) but never reaches
#: one (argument checks, repr, buffers): it runs once. Its parameter overrides the module's
#: fixture parameters; the pure-PyTorch setting runs with or without the kernels.
backend_independent = pytest.mark.parametrize(
    "loss_backend", ["torch"], indirect=True, ids=["any_backend"]
)

#: The ``Tensor`` methods that copy values to the host: each is a device sync on a GPU.
#: ``bool``/``float``/``int``/``index`` conversions, ``item`` and the copies to the CPU
#: (``cpu``, ``tolist``, ``numpy``, ``__array__``). ``.to(device)`` is left out: on a CPU
#: test its device is the CPU whether or not the code means the host.
HOST_READS = frozenset(
    (
        "item",
        "tolist",
        "__bool__",
        "__float__",
        "__int__",
        "__index__",
        "cpu",
        "numpy",
        "__array__",
    )
)


def _in_package(filename: str) -> bool:
    """A frame of hlgauss_torch outside its native kernels' code (which runs on CPU tensors
    only, where reading a scalar is no device sync)."""
    return "hlgauss_torch" in filename and f"{os.sep}native{os.sep}" not in filename


#: torch's files between a ``Tensor`` method written in Python and the mode
_DISPATCH_FILES = frozenset(
    os.path.join(os.path.dirname(torch.__file__), name) for name in ("overrides.py", "_tensor.py")
)


def _caller() -> Any:
    """The frame that called the ``Tensor`` method: methods written in Python (such as
    ``Tensor.__array__``) reach the mode through ``torch/_tensor.py`` and
    ``torch/overrides.py``, whose frames are skipped; any other file is the caller (torch's
    optimizers reading a step count are torch's reads, not the caller's)."""
    frame = sys._getframe(2)
    while frame.f_back is not None and frame.f_code.co_filename in _DISPATCH_FILES:
        frame = frame.f_back
    return frame


class HostSyncCounter(TorchFunctionMode):
    """Counts the host reads (:data:`HOST_READS`) called from code that ``where`` accepts.

    A ``TorchFunctionMode`` sees every ``Tensor`` method called from Python, on any device;
    a ``TorchDispatchMode`` would see ``item`` and the scalar conversions
    (``aten._local_scalar_dense``) but not ``tolist``, ``numpy`` or ``cpu`` of a CPU tensor,
    which dispatch no operator.

    Args:
        where: takes the calling frame's file name; True counts the call. By default,
            hlgauss_torch's own code outside the native kernels.

    Example:
        >>> with HostSyncCounter(lambda filename: True) as syncs:
        ...     _ = torch.ones(1).item()
        >>> syncs.count
        1
    """

    def __init__(self, where: Callable[[str], bool] = _in_package) -> None:
        super().__init__()
        self.where = where
        self.count = 0
        self.calls: list[str] = []

    def __torch_function__(
        self,
        func: Any,
        types: Any,
        args: Sequence[Any] = (),
        kwargs: Mapping[str, Any] | None = None,
    ) -> Any:
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        if name in HOST_READS:
            caller = _caller()
            if self.where(caller.f_code.co_filename):
                self.count += 1
                self.calls.append(f"{name} at {caller.f_code.co_filename}:{caller.f_lineno}")
        return func(*args, **kwargs)

    def reset(self) -> None:
        """Forgets the calls counted so far."""
        self.count = 0
        self.calls.clear()
