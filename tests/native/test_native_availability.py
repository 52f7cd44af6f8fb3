"""The native kernels load when required, honour their environment switches, and every
build the CPU can run (baseline, AVX2, AVX-512) matches the float64 reference."""

from __future__ import annotations

import ctypes
import os

import torch
from _native_reference import (
    make_inputs,
    ref_cross_entropy,
    ref_expected_value,
    ref_row_losses,
    requires_kernels,
    run_python,
)

from hlgauss_torch import _targets, native
from hlgauss_torch import functional as F
from hlgauss_torch._validation import window_size
from hlgauss_torch.native import _abi

pytestmark = requires_kernels


def test_kernels_load_when_required() -> None:
    # CI sets HLGAUSS_REQUIRE_NATIVE=1, so a build that silently fell back fails here.
    info = native.info()
    assert info["available"], info["reason"]
    assert info["lanes"] in (4, 8, 16)
    assert info["library"].endswith(".so")
    if torch.backends.openmp.is_available() and os.environ.get("HLGAUSS_NATIVE_OPENMP") != "0":
        assert info["threads"] == "openmp"  # sharing torch's OpenMP team


def test_hlgauss_native_0_keeps_the_kernels_from_loading() -> None:
    code = "from hlgauss_torch import native; i = native.info(); print(i['available'], i['reason'])"
    assert run_python(code, HLGAUSS_NATIVE="0").strip() == "False disabled by HLGAUSS_NATIVE=0"


def test_hlgauss_native_openmp_0_starts_threads_of_its_own() -> None:
    code = "from hlgauss_torch import native; print(native.info()['threads'])"
    assert run_python(code, HLGAUSS_NATIVE_OPENMP="0").split()[-1] == "pthreads"


def test_every_build_the_cpu_runs_matches_the_reference() -> None:
    # The loader runs only the best build the CPU supports; run the others here directly, so a
    # baseline (SSE2) or AVX2 build that a user's older CPU would load is tested too.
    from pathlib import Path

    folder = Path(native.__file__).parent
    base = ctypes.CDLL(str(folder / "_kernels_base.so"))
    level = int(base.hlg_cpu_level())
    need = {"base": 0, "v3": 3, "v4": 4}
    variants = [p for p in sorted(folder.glob("_kernels_*.so")) if level >= need[p.stem[9:]]]
    assert variants
    logits, start, nw = make_inputs(70, 101, 11, torch.float32, seed=9)
    ref = ref_cross_entropy(logits, start, nw, per_row=True)
    x64 = logits.double().requires_grad_()
    (ref_grad,) = torch.autograd.grad(ref_cross_entropy(x64, start, nw, per_row=True).sum(), x64)
    grid = torch.linspace(-5.0, 5.0, 200_001)
    y = 12 * torch.rand(70, generator=torch.Generator().manual_seed(2)) - 6  # some beyond +-5
    edges, atoms = torch.linspace(-5.0, 5.0, 102), torch.linspace(-5.0, 5.0, 101)
    p_gauss = F.hl_gauss_probs(y.double(), edges.double(), 0.15)
    window = window_size(0.15, 10.0 / 101, 101)  # 6 sigma on each side
    # (kind, support, inverse spacing, float64 target)
    row_cases = [
        (_abi.TARGET_GAUSS, edges, 101 / 10.0, p_gauss),
        (_abi.TARGET_TWO_HOT, atoms, 10.0, F.two_hot_probs(y.double(), atoms.double())),
    ]
    for path in variants:
        lib = ctypes.CDLL(str(path))
        fwd = lib.hlg_ce_forward_f32
        fwd.restype, fwd.argtypes = ctypes.c_double, _abi.TYPED_SIGNATURES["ce_forward"][1]
        rows, grad = torch.empty(70), torch.empty(70, 101)
        fwd(
            logits.data_ptr(), 70, 101, start.data_ptr(), nw.data_ptr(), 11, 0, None, 1.0,
            rows.data_ptr(), grad.data_ptr(), 1,
        )  # fmt: skip
        torch.testing.assert_close(rows.double(), ref, rtol=2e-6, atol=1e-5, msg=path.name)
        torch.testing.assert_close(grad.double(), ref_grad, rtol=1e-6, atol=1e-7, msg=path.name)
        erf = lib.hlg_erf_f32  # each build's vector erf (with and without FMA)
        erf.restype, erf.argtypes = None, [_abi.P, _abi.I64, _abi.P]
        out = torch.empty_like(grid)
        erf(grid.data_ptr(), grid.numel(), out.data_ptr())
        err = (out.double() - torch.special.erf(grid.double())).abs().max().item()
        assert err < 1e-7, (path.name, err)
        targets = lib.hlg_ce_targets_f32  # the in-row HL-Gauss and Two-Hot targets
        targets.restype, targets.argtypes = ctypes.c_double, _abi.TYPED_SIGNATURES["ce_targets"][1]
        for kind, support, inv, p in row_cases:
            rows, grad, nans = torch.empty(70), torch.empty(70, 101), ctypes.c_int64()
            targets(
                logits.data_ptr(), 70, 101, kind, y.data_ptr(), support.data_ptr(), window,
                _targets.INV_SQRT2 / 0.15, 1, -5.0, inv, None, 1.0, rows.data_ptr(),
                grad.data_ptr(), ctypes.addressof(nans), 1,
            )  # fmt: skip
            target_rows, target_grad = ref_row_losses(logits, p)
            torch.testing.assert_close(rows.double(), target_rows, rtol=2e-6, atol=1e-5)
            torch.testing.assert_close(grad.double(), target_grad, rtol=0, atol=3e-7)
        expected = lib.hlg_expected_value_f32  # the readout, row lengths with and without tails
        expected.restype, expected.argtypes = None, _abi.TYPED_SIGNATURES["expected_value"][1]
        for num_bins in (3, 16, 51, 101):
            x, c = logits[:, :num_bins].contiguous(), atoms[:num_bins].contiguous()
            out = torch.empty(70)
            expected(x.data_ptr(), 70, num_bins, c.data_ptr(), out.data_ptr(), 1)
            torch.testing.assert_close(out.double(), ref_expected_value(x, c), rtol=0, atol=1e-6)
