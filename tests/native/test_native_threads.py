"""The native kernels split rows over threads (OpenMP or their own) with the same results as
one thread, across Python threads and after fork()."""

from __future__ import annotations

import ctypes
import os

import pytest
import torch
from _native_reference import (
    make_inputs,
    requires_kernels,
    run_python,
)
from torch import Tensor

from hlgauss_torch import HLGaussLoss, _backend, native
from hlgauss_torch.native import _abi, _loader, _threads
from hlgauss_torch.native import _ops as kernels

pytestmark = requires_kernels


def test_concurrent_python_threads_get_correct_results() -> None:
    """Several Python threads in the kernels at once (each leads its own OpenMP team)."""
    import concurrent.futures

    loss = HLGaussLoss(-10.0, 10.0, 101)
    g = torch.Generator().manual_seed(4)
    inputs = [
        (torch.randn(2000, 101, generator=g), 25 * torch.rand(2000, generator=g) - 12.5)
        for _ in range(4)
    ]

    def run(i: int) -> tuple[Tensor, Tensor]:
        x = inputs[i][0].clone().requires_grad_()
        out = loss(x, inputs[i][1])
        (grad,) = torch.autograd.grad(out, x)
        return out.detach(), grad

    serial = [run(i) for i in range(4)]
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with concurrent.futures.ThreadPoolExecutor(4) as pool:
            parallel = list(pool.map(run, [0, 1, 2, 3] * 3))
    finally:
        torch.set_num_threads(threads)
    for i, (out, grad) in enumerate(parallel):
        torch.testing.assert_close(out, serial[i % 4][0], rtol=1e-6, atol=0)
        assert torch.equal(grad, serial[i % 4][1])


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork()")
def test_a_forked_child_does_not_enter_the_parents_openmp_team() -> None:
    """libgomp's team does not survive fork(); the child's kernels start their own threads."""
    code = """
import os, torch
from hlgauss_torch import native
from hlgauss_torch.native import _ops as kernels, _threads
torch.set_num_threads(2)
n = 3 * _threads.OPENMP_GRAIN_LOGITS // 51 + 1
logits, nw = torch.randn(n, 51), torch.full((n, 51), -1.0 / 51)
parent = native.info()["threads"]
kernels.cross_entropy(logits, None, nw, False)  # the parent's team runs
pid = os.fork()
if pid == 0:
    ok = native.info()["threads"] == "pthreads"
    kernels.cross_entropy(logits, None, nw, False)
    os._exit(0 if ok else 3)
print(parent, os.waitpid(pid, 0)[1])
"""
    out = run_python(code)
    assert out.split()[-1] == "0", out


@pytest.mark.parametrize("mode", ["openmp", "pthreads"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cross_entropy_is_the_same_on_one_and_three_threads(dtype: torch.dtype, mode: str) -> None:
    if mode == "openmp" and not torch.backends.openmp.is_available():
        pytest.skip("this torch build has no OpenMP runtime to share")
    # above the threshold with K = 51 in either mode
    n = max(_threads.PTHREAD_MIN_LOGITS, 3 * _threads.OPENMP_GRAIN_LOGITS) // 50 + 7
    logits, start, nw = make_inputs(n, 51, 11, dtype, seed=3)
    threads = torch.get_num_threads()
    results = []
    try:
        with _backend.force(threads=mode):
            for t in (1, 3):
                torch.set_num_threads(t)
                x = logits.clone().requires_grad_()
                out = kernels.cross_entropy(x, start, nw, False)
                (grad,) = torch.autograd.grad(out, x)
                results.append((out, grad))
    finally:
        torch.set_num_threads(threads)
    (o1, g1), (o3, g3) = results
    torch.testing.assert_close(o1, o3, rtol=1e-6, atol=0)  # the total is summed in float64
    assert torch.equal(g1, g3)  # rows are independent: bit-identical


@pytest.mark.skipif(
    native.info()["threads"] != "openmp", reason="target kernels use threads only with OpenMP"
)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_target_kernels_split_over_threads_give_the_same_result(dtype: torch.dtype) -> None:
    """Rows split over an OpenMP team: bit-identical outputs, NaN counts summed over threads."""
    g = torch.Generator().manual_seed(11)
    n, k, window = 5003, 101, 11
    y = (30 * torch.rand(n, generator=g) - 15).to(dtype)  # some beyond the support
    y[[0, 1700, 3333, n - 1]] = float("nan")
    edges = torch.linspace(-10.0, 10.0, k + 1, dtype=dtype)
    z = torch.linspace(-10.0, 10.0, k, dtype=dtype)
    q = torch.softmax(torch.randn(n, k, generator=g, dtype=dtype), -1)
    r = (8 * torch.randn(n, generator=g)).to(dtype)
    gamma, done = torch.tensor([0.99], dtype=dtype), (torch.rand(n, generator=g) < 0.1).to(dtype)
    kernels = _loader.KERNELS[dtype]

    logits = q.log()  # any logits
    # (kind, support, origin, inverse spacing) of the targets built in the rows
    row_kinds = [
        (_abi.TARGET_GAUSS, edges, k / 20.0),
        (_abi.TARGET_TWO_HOT, z, (k - 1) / 20.0),
    ]

    def run(threads: int) -> tuple[list[int], list[Tensor]]:
        x, start = torch.empty(n, window + 1, dtype=dtype), torch.empty(n, dtype=torch.int64)
        counts = [
            kernels["gauss_edges"](
                y.data_ptr(), n, edges.data_ptr(), k, window, 2.0, 1, -10.0, k / 20.0,
                start.data_ptr(), x.data_ptr(), threads,
            )
        ]  # fmt: skip
        out = torch.empty(n, k, dtype=dtype)
        kernels["c51_project"](
            q.data_ptr(), n, k, r.data_ptr(), gamma.data_ptr(), 0, done.data_ptr(),
            z.data_ptr(), out.data_ptr(), threads,
        )  # fmt: skip
        tensors = [x, start, out]
        for kind, support, inv_spacing in row_kinds:
            rows, grad, nans = torch.empty(n, dtype=dtype), torch.empty_like(q), ctypes.c_int64()
            kernels["ce_targets"](
                logits.data_ptr(), n, k, kind, y.data_ptr(), support.data_ptr(), window, 2.0, 1,
                -10.0, inv_spacing, None, 1.0, rows.data_ptr(), grad.data_ptr(),
                ctypes.addressof(nans), threads,
            )  # fmt: skip
            counts.append(nans.value)
            tensors += [rows, grad]
        return counts, tensors

    (counts_1, tensors_1), (counts_3, tensors_3) = run(1), run(3)
    assert counts_1 == counts_3 == [4, 4, 4]
    for a, b in zip(tensors_1, tensors_3, strict=True):
        assert torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_expected_value_is_the_same_on_one_and_three_threads(dtype: torch.dtype) -> None:
    logits = torch.randn(3000, 101, dtype=dtype)
    centers = torch.linspace(-10.0, 10.0, 101, dtype=dtype)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = kernels.softmax_expectation(logits, centers)
        torch.set_num_threads(3)
        assert _threads.threads(logits.numel()) > 1 or native.info()["threads"] != "openmp"
        three = kernels.softmax_expectation(logits, centers)
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(one, three)
