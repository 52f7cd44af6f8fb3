"""The host-sync counter the SB3 tests use (tests/_helpers.py): it sees every host read, once,
from the code it is told to watch, and nothing else."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from _helpers import HostSyncCounter

READS: dict[str, str] = {
    "item": "t.item()",
    "bool": "bool(t)",
    "if": "1 if t else 0",
    "float": "float(t)",
    "int": "int(t)",
    "index": "[0, 1][t.long()]",
    "tolist": "t.tolist()",
    "cpu": "t.cpu()",
    "numpy": "t.numpy()",
    "array": "np.asarray(t)",
}


def _run_from(filename: str, source: str) -> None:
    """Runs ``source`` as if it were code of ``filename`` (the counter reads the caller's file)."""
    namespace: dict[str, Any] = {"t": torch.ones(()), "torch": torch, "np": np}
    exec(compile(source, filename, "exec"), namespace)


PACKAGE_FILE = os.path.join(os.sep, "site", "hlgauss_torch", "losses.py")
NATIVE_FILE = os.path.join(os.sep, "site", "hlgauss_torch", "native", "_ops.py")


@pytest.mark.parametrize("source", list(READS.values()), ids=list(READS))
def test_each_host_read_from_the_package_is_counted_once(source: str) -> None:
    with HostSyncCounter() as syncs:
        _run_from(PACKAGE_FILE, source)
    assert syncs.count == 1, syncs.calls


@pytest.mark.parametrize("filename", [NATIVE_FILE, __file__], ids=["native", "elsewhere"])
def test_reads_outside_the_watched_code_are_not_counted(filename: str) -> None:
    with HostSyncCounter() as syncs:
        for source in READS.values():
            _run_from(filename, source)
    assert syncs.count == 0, syncs.calls


@pytest.mark.parametrize(
    "source",
    ["t + 1", "t.to(torch.float64)", "t.sum().clone()", "torch.where(t > 0, t, -t)"],
)
def test_device_side_work_is_not_a_host_read(source: str) -> None:
    with HostSyncCounter() as syncs:
        _run_from(PACKAGE_FILE, source)
    assert syncs.count == 0, syncs.calls


def test_the_counter_watches_what_it_is_told_and_can_be_reset() -> None:
    where: Callable[[str], bool] = lambda filename: filename == __file__  # noqa: E731
    with HostSyncCounter(where) as syncs:
        torch.ones(()).item()
        _run_from(PACKAGE_FILE, "t.item()")
        assert syncs.count == 1
        syncs.reset()
        torch.ones(2).tolist()
    assert syncs.count == 1 and "tolist" in syncs.calls[0]
