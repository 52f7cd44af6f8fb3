"""Shared pieces of the native-kernel tests: float64 references, inputs, a fresh interpreter."""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Any

import pytest
import torch
from torch import Tensor

from benchmarks._common import cpu_peak_bytes
from hlgauss_torch import native
from hlgauss_torch.native import _ops as kernels

#: skips a module when the kernels did not load (unless CI requires them)
requires_kernels = pytest.mark.skipif(
    not native.available() and os.environ.get("HLGAUSS_REQUIRE_NATIVE") != "1",
    reason=f"native kernels not loaded: {native.info()['reason']}",
)


def ref_cross_entropy(
    logits: torch.Tensor, start: torch.Tensor | None, nw: torch.Tensor, per_row: bool
) -> torch.Tensor:
    """``sum_j nw_j log_softmax(l)_{start + j}`` in float64 through PyTorch autograd."""
    n, k = nw.shape
    logp = torch.log_softmax(logits.double(), -1)
    s = torch.zeros(n, dtype=torch.long) if start is None else start
    win = logp.gather(1, s.unsqueeze(-1) + torch.arange(k))
    rows = (win * nw.double()).sum(-1)
    return rows if per_row else rows.sum()


def make_inputs(
    n: int, num_bins: int, k: int, dtype: torch.dtype, seed: int, scale: float = 3.0
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    logits = (scale * torch.randn(n, num_bins, generator=g)).to(dtype)
    start = None if k == num_bins else torch.randint(0, num_bins - k + 1, (n,), generator=g)
    p = torch.rand(n, k, generator=g, dtype=torch.float64)
    nw = -(p / p.sum(-1, keepdim=True)).to(dtype)
    return logits, start, nw


def run_python(code: str, **env: str) -> str:
    """Standard output of ``code`` run by a fresh interpreter with ``env`` added."""
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=dict(os.environ, **env),
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    return out.stdout


def row_target_ce(
    kind: str,
    logits: Tensor,
    y: Tensor,
    support: Tensor,
    uniform: tuple[float, float] | None,
    rows: Tensor | None = None,
    per_row: bool = True,
    **target: Any,
) -> tuple[Tensor, Tensor, int]:
    """The row-target kernel's output, the logits' gradient (of the sum) and the NaN count."""
    x = logits.clone().requires_grad_()
    out, nans = kernels.row_target_cross_entropy(
        x, y, kind, support, uniform, rows, 1.0, per_row, **target
    )
    (grad,) = torch.autograd.grad(out.sum(), x)
    return out.detach(), grad, nans


def ref_row_losses(logits: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
    """Per-row ``-sum p log_softmax(l)`` and the gradient of their sum, in float64."""
    x = logits.double().requires_grad_()
    rows = ref_cross_entropy(x, None, -p.double(), per_row=True)
    (grad,) = torch.autograd.grad(rows.sum(), x)
    return rows.detach(), grad


EDGE_SETS = {
    "uniform": (torch.linspace(-3.0, 5.0, 17), True),
    "custom": (torch.tensor([-4.0, -1.0, -0.5, 0.0, 0.1, 0.3, 1.0, 2.5, 6.0]), False),
}


def ref_expected_value(logits: Tensor, centers: Tensor) -> Tensor:
    return torch.softmax(logits.double(), -1) @ centers.double()


def peak_bytes(step: Any) -> int:
    step()  # warm
    return cpu_peak_bytes(step)
