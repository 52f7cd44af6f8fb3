"""The native CPU kernels: the fused cross-entropy against a float64 reference, its
gradient (gradcheck), edge cases of the logits, threading, and how the path is chosen.

The loss-level tests (test_hl_gauss, test_two_hot, test_c51, test_fast_paths,
test_module_behaviour) run once per backend; this module tests the kernel itself.
"""

from __future__ import annotations

import ctypes
import math
import os
import subprocess
import sys
from typing import Any

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import Tensor

from benchmarks._common import cpu_peak_bytes
from hlgauss_torch import HLGaussLoss, TwoHotLoss, _backend, _targets, native
from hlgauss_torch import functional as F
from hlgauss_torch._validation import window_size
from hlgauss_torch.native import _abi, _loader, _threads

pytestmark = pytest.mark.skipif(
    not native.available() and os.environ.get("HLGAUSS_REQUIRE_NATIVE") != "1",
    reason=f"native kernels not loaded: {native.info()['reason']}",
)


def _ref(
    logits: torch.Tensor, start: torch.Tensor | None, nw: torch.Tensor, per_row: bool
) -> torch.Tensor:
    """``sum_j nw_j log_softmax(l)_{start + j}`` in float64 through PyTorch autograd."""
    n, k = nw.shape
    logp = torch.log_softmax(logits.double(), -1)
    s = torch.zeros(n, dtype=torch.long) if start is None else start
    win = logp.gather(1, s.unsqueeze(-1) + torch.arange(k))
    rows = (win * nw.double()).sum(-1)
    return rows if per_row else rows.sum()


def _inputs(
    n: int, num_bins: int, k: int, dtype: torch.dtype, seed: int, scale: float = 3.0
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    logits = (scale * torch.randn(n, num_bins, generator=g)).to(dtype)
    start = None if k == num_bins else torch.randint(0, num_bins - k + 1, (n,), generator=g)
    p = torch.rand(n, k, generator=g, dtype=torch.float64)
    nw = -(p / p.sum(-1, keepdim=True)).to(dtype)
    return logits, start, nw


def test_loaded_when_required() -> None:
    # CI sets HLGAUSS_REQUIRE_NATIVE=1, so a build that silently fell back fails here.
    info = native.info()
    assert info["available"], info["reason"]
    assert info["lanes"] in (4, 8, 16)
    assert info["library"].endswith(".so")
    if torch.backends.openmp.is_available() and os.environ.get("HLGAUSS_NATIVE_OPENMP") != "0":
        assert info["threads"] == "openmp"  # sharing torch's OpenMP team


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


def _python(code: str, **env: str) -> str:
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


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork()")
def test_a_forked_child_does_not_enter_the_parents_openmp_team() -> None:
    """libgomp's team does not survive fork(); the child's kernels start their own threads."""
    code = """
import os, torch
from hlgauss_torch import native
torch.set_num_threads(2)
n = 3 * native.OPENMP_GRAIN_LOGITS // 51 + 1
logits, nw = torch.randn(n, 51), torch.full((n, 51), -1.0 / 51)
parent = native.info()["threads"]
native.cross_entropy(logits, None, nw, False)  # the parent's team runs
pid = os.fork()
if pid == 0:
    ok = native.info()["threads"] == "pthreads"
    native.cross_entropy(logits, None, nw, False)
    os._exit(0 if ok else 3)
print(parent, os.waitpid(pid, 0)[1])
"""
    out = _python(code)
    assert out.split()[-1] == "0", out


def test_openmp_sharing_can_be_turned_off() -> None:
    code = "from hlgauss_torch import native; print(native.info()['threads'])"
    assert _python(code, HLGAUSS_NATIVE_OPENMP="0").split()[-1] == "pthreads"


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 40),
    num_bins=st.sampled_from([2, 3, 7, 15, 16, 17, 31, 32, 33, 51, 64, 101, 128, 257]),
    window=st.integers(1, 24),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    per_row=st.booleans(),
    scale=st.sampled_from([0.0, 1.0, 30.0, 1e3]),
    seed=st.integers(0, 2**16),
)
def test_matches_float64_reference(
    n: int,
    num_bins: int,
    window: int,
    dtype: torch.dtype,
    per_row: bool,
    scale: float,
    seed: int,
) -> None:
    k = min(window, num_bins)
    logits, start, nw = _inputs(n, num_bins, k, dtype, seed, scale)
    x = logits.clone().requires_grad_()
    out = native.cross_entropy(x, start, nw, per_row)
    assert out.dtype == dtype
    assert out.shape == ((n,) if per_row else ())
    gout = torch.randn(out.shape, dtype=dtype)
    (grad,) = torch.autograd.grad(out, x, gout)
    x64 = logits.double().requires_grad_()
    ref = _ref(x64, start, nw, per_row)
    (ref_grad,) = torch.autograd.grad(ref, x64, gout.double())
    # float32: ~1e-6 relative in the log-probabilities, whose size grows with the logits' scale
    tol = 1e-12 if dtype == torch.float64 else 4e-6
    atol = tol * (1.0 + scale) * (n if not per_row else 1)
    torch.testing.assert_close(out.double(), ref, rtol=tol, atol=atol)
    torch.testing.assert_close(grad.double(), ref_grad, rtol=tol, atol=tol * (1.0 + scale))


@pytest.mark.parametrize("per_row", [False, True])
@pytest.mark.parametrize(("num_bins", "k"), [(7, 7), (21, 5), (40, 40), (33, 2)])
def test_gradcheck(num_bins: int, k: int, per_row: bool) -> None:
    logits, start, nw = _inputs(6, num_bins, k, torch.float64, seed=num_bins + k)
    x = logits.requires_grad_()
    assert torch.autograd.gradcheck(lambda t: native.cross_entropy(t, start, nw, per_row), (x,))


def test_float32_exp_is_accurate_over_the_whole_range() -> None:
    # The float32 kernel's own exp: softmax of rows spanning [-87, 0] after the shift, and of
    # rows whose entries differ by less than one ulp of their size.
    logits = torch.stack(
        [torch.linspace(-87.0, 0.0, 101), torch.full((101,), 1e4) + torch.arange(101) * 1e-3]
    )
    nw = -torch.full((2, 101), 1.0 / 101)
    x = logits.clone().requires_grad_()
    out = native.cross_entropy(x, None, nw, True)
    (grad,) = torch.autograd.grad(out.sum(), x)
    x64 = logits.double().requires_grad_()
    ref = _ref(x64, None, nw, True)
    (ref_grad,) = torch.autograd.grad(ref.sum(), x64)
    torch.testing.assert_close(out.double(), ref, rtol=2e-7, atol=1e-5)
    torch.testing.assert_close(grad.double(), ref_grad, rtol=0, atol=2e-7)


def test_extreme_logits_behave_like_log_softmax() -> None:
    inf, nan = float("inf"), float("nan")
    logits = torch.tensor(
        [
            [0.0, -inf, 1.0, 2.0],  # -inf outside the window: finite loss, zero gradient there
            [nan, 0.0, 0.0, 0.0],  # NaN anywhere: NaN, as torch.log_softmax gives
            [0.0, 0.0, inf, 0.0],  # +inf: NaN, as torch.log_softmax gives
            [-inf, -inf, -inf, -inf],  # nothing finite: NaN
            [1e30, -1e30, 0.0, 5.0],  # huge finite values stay finite
        ]
    )
    start = torch.tensor([2, 0, 0, 0, 0])
    nw = torch.full((5, 2), -0.5)
    x = logits.clone().requires_grad_()
    out = native.cross_entropy(x, start, nw, True)
    (grad,) = torch.autograd.grad(out.sum(), x)
    ref = _ref(logits, start, nw, True)
    torch.testing.assert_close(out.double(), ref, equal_nan=True)
    assert torch.isfinite(out[[0, 4]]).all()
    assert grad[0, 1] == 0.0
    assert torch.isfinite(grad[[0, 4]]).all()
    assert torch.isnan(out[1:4]).all()


@pytest.mark.parametrize("mode", ["openmp", "pthreads"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_threads_give_the_same_result(dtype: torch.dtype, mode: str) -> None:
    if mode == "openmp" and not torch.backends.openmp.is_available():
        pytest.skip("this torch build has no OpenMP runtime to share")
    # above the threshold with K = 51 in either mode
    n = max(native.PTHREAD_MIN_LOGITS, 3 * native.OPENMP_GRAIN_LOGITS) // 50 + 7
    logits, start, nw = _inputs(n, 51, 11, dtype, seed=3)
    threads = torch.get_num_threads()
    previous = _threads.set_mode(mode)
    results = []
    try:
        for t in (1, 3):
            torch.set_num_threads(t)
            x = logits.clone().requires_grad_()
            out = native.cross_entropy(x, start, nw, False)
            (grad,) = torch.autograd.grad(out, x)
            results.append((out, grad))
    finally:
        torch.set_num_threads(threads)
        _threads.set_mode(previous)
    (o1, g1), (o3, g3) = results
    torch.testing.assert_close(o1, o3, rtol=1e-6, atol=0)  # the total is summed in float64
    assert torch.equal(g1, g3)  # rows are independent: bit-identical


def test_retained_graph_and_non_contiguous_inputs() -> None:
    base = torch.randn(51, 30, requires_grad=True)
    logits = base.t()  # (30, 51), not contiguous
    loss = HLGaussLoss(-5.0, 5.0, 51)
    y = 4 * torch.randn(30)
    out = loss(logits, y)
    grads = [torch.autograd.grad(out, base, retain_graph=True)[0] for _ in range(2)]
    assert torch.equal(grads[0], grads[1])
    previous = native.set_enabled(False)
    try:
        ref = loss(logits, y)
        (ref_grad,) = torch.autograd.grad(ref, base)
    finally:
        native.set_enabled(previous)
    torch.testing.assert_close(out, ref)
    torch.testing.assert_close(grads[0], ref_grad)


@pytest.mark.parametrize(
    "make", [lambda: HLGaussLoss(-10.0, 10.0, 51), lambda: TwoHotLoss(-10.0, 10.0, 51)]
)
@pytest.mark.parametrize("shape", [(32, 51), (300, 7, 51)])
@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_losses_agree_across_backends(make, shape: tuple[int, ...], reduction: str) -> None:  # type: ignore[no-untyped-def]
    loss = make()
    loss.reduction = reduction
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(shape, generator=g)
    y = 12 * torch.randn(shape[:-1], generator=g)  # some outside the support
    weight = torch.rand(shape[:-1], generator=g)
    mask = torch.rand(shape[:-1], generator=g) > 0.2
    results = []
    for enabled in (True, False):
        previous = native.set_enabled(enabled)
        try:
            x = logits.clone().requires_grad_()
            out = loss(x, y, weight=weight, mask=mask)
            (grad,) = torch.autograd.grad(out.sum(), x)
            results.append((out, grad))
        finally:
            native.set_enabled(previous)
    (o_n, g_n), (o_t, g_t) = results
    torch.testing.assert_close(o_n, o_t, rtol=2e-6, atol=2e-6)
    torch.testing.assert_close(g_n, g_t, rtol=2e-6, atol=1e-7)


def _usable(t: torch.Tensor) -> bool:
    return _backend.native_usable(t.device.type, t.dtype)


def test_dispatch_rules() -> None:
    x = torch.zeros(4, 5)
    assert _usable(x)
    assert _usable(x.double())
    assert not _usable(x.half())  # losses upcast first; the kernel takes float32/64
    assert not _usable(x.to(torch.bfloat16))
    previous = native.set_enabled(False)
    try:
        assert not _usable(x)
        assert native.info()["enabled"] is False
    finally:
        native.set_enabled(previous)

    seen = []

    def f(t: torch.Tensor) -> torch.Tensor:
        seen.append(_usable(t))
        return t.sum()

    torch.func.vmap(f)(torch.zeros(3, 4))
    assert seen == [False]  # under torch.func transforms the pure-PyTorch path is used


def test_environment_variable_disables_loading() -> None:
    code = "from hlgauss_torch import native; i = native.info(); print(i['available'], i['reason'])"
    assert _python(code, HLGAUSS_NATIVE="0").strip() == "False disabled by HLGAUSS_NATIVE=0"


def test_functional_losses_use_it(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []
    names = ("cross_entropy", "probs_cross_entropy", "hl_gauss_cross_entropy")
    for name in (*names, "row_target_cross_entropy"):
        original = getattr(native, name)

        def spy(*args: object, _f: object = original, _n: str = name, **kw: object) -> object:
            calls.append(_n)
            return _f(*args, **kw)  # type: ignore[operator]

        monkeypatch.setattr(native, name, spy)
    edges = torch.linspace(-1.0, 1.0, 12)
    small, large = torch.zeros(4, 11), torch.zeros(F.NATIVE_MIN_LOGITS // 11 + 1, 11)
    huge = torch.zeros(F.NATIVE_ROW_MAX_LOGITS // 11 + 1, 11)
    for logits in (small, large, huge):
        y = torch.zeros(logits.shape[0])
        F.hl_gauss_loss(logits, y, edges, sigma=0.1)
        F.two_hot_loss(logits, y, edges[1:])
        F.cross_entropy_with_probs(logits, torch.full(logits.shape, 1 / 11))
    # HL-Gauss and Two-Hot build their targets in the kernel's rows (HL-Gauss takes its window
    # edges first from NATIVE_ROW_MAX_LOGITS); a CE against given probabilities needs the
    # native kernel only from NATIVE_MIN_LOGITS
    row = "row_target_cross_entropy"
    probs = "probs_cross_entropy"
    small_calls, large_calls = [row, row], [row, row, probs]
    assert calls == [*small_calls, *large_calls, "hl_gauss_cross_entropy", row, probs]


def _row_ce(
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
    out, nans = native.row_target_cross_entropy(
        x, y, kind, support, uniform, rows, 1.0, per_row, **target
    )
    (grad,) = torch.autograd.grad(out.sum(), x)
    return out.detach(), grad, nans


def _ce_rows_ref(logits: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
    """Per-row ``-sum p log_softmax(l)`` and the gradient of their sum, in float64."""
    x = logits.double().requires_grad_()
    rows = _ref(x, None, -p.double(), per_row=True)
    (grad,) = torch.autograd.grad(rows.sum(), x)
    return rows.detach(), grad


EDGE_SETS = {
    "uniform": (torch.linspace(-3.0, 5.0, 17), True),
    "custom": (torch.tensor([-4.0, -1.0, -0.5, 0.0, 0.1, 0.3, 1.0, 2.5, 6.0]), False),
}


@pytest.mark.parametrize("name", sorted(EDGE_SETS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_hl_gauss_target_kernels_match_the_torch_path(name: str, dtype: torch.dtype) -> None:
    edges, is_uniform = EDGE_SETS[name]
    edges = edges.to(dtype)
    k = edges.numel() - 1
    uniform = (float(edges[0]), float(edges[1] - edges[0])) if is_uniform else None
    # on edges, between them, at both ends, beyond them, far beyond, and NaN
    y = torch.cat([edges, (edges[1:] + edges[:-1]) / 2, torch.tensor([-1e30, 1e30, 7.0, -9.0])])
    y = torch.cat([y, torch.tensor([float("nan")])]).to(dtype)
    sigma = 0.3 if is_uniform else 0.02  # both give windows narrower than the support
    window = window_size(sigma, float((edges[1:] - edges[:-1]).min()), k, dtype)
    assert window < k
    _, p = _targets.hl_gauss_window_fast(y.double(), edges.double(), sigma, k, uniform)  # all bins
    # the window reaches 6 sigma in float32 and 9 sigma in float64: below either's resolution
    tol = 1e-12 if dtype == torch.float64 else 3e-7
    # the whole loss with the target built in the kernel's rows: per-row values and gradient
    g = torch.Generator().manual_seed(3)
    logits = (3 * torch.randn(y.numel(), k, generator=g)).to(dtype)
    rows, grad, nans = _row_ce("hl_gauss", logits, y, edges, uniform, sigma=sigma, window=window)
    assert nans == 1
    ref_rows, ref_grad = _ce_rows_ref(logits[:-1], p[:-1])
    torch.testing.assert_close(rows[:-1].double(), ref_rows, rtol=0, atol=30 * tol)
    torch.testing.assert_close(grad[:-1].double(), ref_grad, rtol=0, atol=tol)
    assert math.isnan(rows[-1].item()) and torch.isnan(grad[-1]).all()
    # row factors r_n scale each row's value and gradient (a weighted or masked reduction)
    r = torch.rand(y.numel() - 1, generator=g).to(dtype)
    total, grad_r, _ = _row_ce(
        "hl_gauss", logits[:-1], y[:-1], edges, uniform, r, False, sigma=sigma, window=window
    )
    torch.testing.assert_close(total.double(), (r.double() * ref_rows).sum(), rtol=1e-6, atol=0)
    torch.testing.assert_close(
        grad_r.double(), r.double().unsqueeze(-1) * ref_grad, rtol=0, atol=tol
    )
    p = p.to(dtype)
    # the window form: the same masses, found from the standardised edges
    x = torch.empty(y.numel(), window + 1, dtype=dtype)
    start = torch.empty(y.numel(), dtype=torch.int64)
    edges_kernel = _loader.KERNELS[dtype]["gauss_edges"]
    lo, width = uniform or (0.0, 1.0)
    nans = edges_kernel(
        y.data_ptr(), y.numel(), edges.contiguous().data_ptr(), k, window,
        _targets.INV_SQRT2 / sigma, int(uniform is not None), lo, 1.0 / width,
        start.data_ptr(), x.data_ptr(), 1,
    )  # fmt: skip
    assert nans == 1
    assert int(start.min()) >= 0 and int(start.max()) <= k - window
    e = torch.special.erf(x[:-1])
    p_win = torch.diff(e, dim=-1) / (e[:, -1:] - e[:, :1])
    dense = torch.zeros(y.numel() - 1, k, dtype=dtype)
    dense.scatter_(1, start[:-1, None] + torch.arange(window), p_win)
    torch.testing.assert_close(dense, p[:-1], rtol=0, atol=tol)


def test_vector_erf_is_as_accurate_as_pytorchs() -> None:
    """The kernels' float32 erf against float64 over [-6, 6], ends, zeros, inf and NaN."""
    lib = _loader.library()
    lib.hlg_erf_f32.restype, lib.hlg_erf_f32.argtypes = None, [_abi.P, _abi.I64, _abi.P]
    grid = torch.linspace(-6.0, 6.0, 1_200_001, dtype=torch.float64)
    special = torch.tensor([0.0, -0.0, 1e-30, -1e-30, 1e-45, 0.875, -0.875, 3.92, 4.0, -4.0])
    x = torch.cat([grid.float(), special, torch.tensor([math.inf, -math.inf, math.nan])])
    out = torch.empty_like(x)
    lib.hlg_erf_f32(x.data_ptr(), x.numel(), out.data_ptr())
    n = x.numel() - 3
    ref = torch.special.erf(x[:n].double())
    err = (out[:n].double() - ref).abs().max().item()
    torch_err = (torch.special.erf(x[:n]).double() - ref).abs().max().item()
    assert err < 1e-7, (err, torch_err)  # 5.8e-8 with FMA (AVX2, AVX-512), 8.7e-8 without
    assert out[-3].item() == 1.0 and out[-2].item() == -1.0 and math.isnan(out[-1].item())
    assert (out[:n].abs() <= 1).all() and torch.equal(out[:n].sign(), x[:n].sign())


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


@pytest.mark.parametrize("name", sorted(EDGE_SETS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_two_hot_target_kernel_matches_two_hot_probs(name: str, dtype: torch.dtype) -> None:
    z, is_uniform = EDGE_SETS[name]
    z = z.to(dtype)
    uniform = (float(z[0]), float(z[1] - z[0])) if is_uniform else None
    y = torch.cat([z, (z[1:] + z[:-1]) / 2, torch.tensor([-1e30, 1e30, 7.0, -9.0, 0.05])])
    y = torch.cat([y, torch.tensor([float("nan")])]).to(dtype)
    expected = F.two_hot_probs(y[:-1].double(), z.double())
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    g = torch.Generator().manual_seed(4)
    logits = (3 * torch.randn(y.numel(), z.numel(), generator=g)).to(dtype)
    rows, grad, nans = _row_ce("two_hot", logits, y, z, uniform)
    assert nans == 1
    ref_rows, ref_grad = _ce_rows_ref(logits[:-1], expected)
    torch.testing.assert_close(rows[:-1].double(), ref_rows, rtol=0, atol=30 * tol)
    torch.testing.assert_close(grad[:-1].double(), ref_grad, rtol=0, atol=tol)
    assert math.isnan(rows[-1].item()) and torch.isnan(grad[-1]).any()
    # the gradient is softmax - p: its two-hot part is exactly the pair around each target
    p_from_grad = torch.softmax(logits[:-1].double(), -1) - grad[:-1].double()
    torch.testing.assert_close(p_from_grad, expected, rtol=0, atol=10 * tol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_c51_projection_matches_the_torch_path(dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(5)
    n, k = 300, 51
    z = torch.linspace(-10.0, 10.0, k, dtype=dtype)
    q = torch.softmax(3 * torch.randn(n, k, generator=g, dtype=dtype), -1)
    r = 8 * torch.randn(n, generator=g, dtype=dtype)
    r[:5] = torch.tensor([1e30, -1e30, 10.0, -10.0, 0.0], dtype=dtype)  # ends, on an atom
    dones = torch.rand(n, generator=g) < 0.2
    gammas = torch.rand(n, generator=g, dtype=dtype) * 1.2
    gammas[5:10] = -0.5  # Tz decreasing along the atoms: the bracket search restarts
    for discounts in (0.99, gammas):
        out = F.categorical_projection(q, r, discounts, dones, z)
        previous = native.set_enabled(False)
        try:
            ref = F.categorical_projection(q, r, discounts, dones, z)
        finally:
            native.set_enabled(previous)
        tol = 1e-12 if dtype == torch.float64 else 2e-6
        torch.testing.assert_close(out, ref, rtol=0, atol=tol)
        torch.testing.assert_close(out.sum(-1), torch.ones(n, dtype=dtype), rtol=0, atol=tol)
    r_nan = r.clone()
    r_nan[0] = float("nan")
    out = F.categorical_projection(q, r_nan, 0.99, dones, z)
    assert torch.isnan(out[0]).any() and torch.isfinite(out[1:]).all()


@pytest.mark.parametrize("path", ["row_target", "window_edges"])
@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_upstream_gradients_and_reuse_of_the_forward_gradient(reduction: str, path: str) -> None:
    # The fused path computes the gradient for g = 1 in the forward; the backward scales it.
    # "native_edges": HL-Gauss's large-batch path, window edges, then torch's erf
    with _backend.force("native_edges" if path == "window_edges" else "default"):
        loss = HLGaussLoss(-5.0, 5.0, 51, reduction=reduction)
        n = F.NATIVE_MIN_LOGITS // 51 + 3
        g = torch.Generator().manual_seed(1)
        logits = torch.randn(n, 51, generator=g)
        y = 4 * torch.randn(n, generator=g)
        upstream = torch.rand(n, generator=g) if reduction == "none" else torch.tensor(0.3)

        def grads(enabled: bool) -> list[torch.Tensor]:
            previous = native.set_enabled(enabled)
            try:
                x = logits.clone().requires_grad_()
                out = loss(x, y)
                first = torch.autograd.grad(out, x, upstream, retain_graph=True)[0]
                second = torch.autograd.grad(out, x, upstream, retain_graph=True)[0]
                last = torch.autograd.grad(out, x, upstream)[0]  # frees the graph: no copy
                return [first, second, last]
            finally:
                native.set_enabled(previous)

        # the row path's float32 erf is the kernels' own (within 6e-8 of the truth, as PyTorch's
        # is), so its target differs from PyTorch's by float32 rounding; the window-edges path
        # takes PyTorch's erf and agrees more closely
        atol = 1e-7 if path == "row_target" else 1e-8
        for got, ref in zip(grads(True), grads(False), strict=True):
            torch.testing.assert_close(got, ref, rtol=1e-5, atol=atol)
        native_grads = grads(True)  # the three calls of one graph agree exactly
        assert torch.equal(native_grads[0], native_grads[1])
        assert torch.equal(native_grads[0], native_grads[2])


def test_every_built_variant_matches_the_reference() -> None:
    # The loader runs only the best build the CPU supports; run the others here directly, so a
    # baseline (SSE2) or AVX2 build that a user's older CPU would load is tested too.
    import ctypes
    from pathlib import Path

    folder = Path(native.__file__).parent
    base = ctypes.CDLL(str(folder / "_kernels_base.so"))
    level = int(base.hlg_cpu_level())
    need = {"base": 0, "v3": 3, "v4": 4}
    variants = [p for p in sorted(folder.glob("_kernels_*.so")) if level >= need[p.stem[9:]]]
    assert variants
    logits, start, nw = _inputs(70, 101, 11, torch.float32, seed=9)
    ref = _ref(logits, start, nw, per_row=True)
    x64 = logits.double().requires_grad_()
    (ref_grad,) = torch.autograd.grad(_ref(x64, start, nw, per_row=True).sum(), x64)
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
            target_rows, target_grad = _ce_rows_ref(logits, p)
            torch.testing.assert_close(rows.double(), target_rows, rtol=2e-6, atol=1e-5)
            torch.testing.assert_close(grad.double(), target_grad, rtol=0, atol=3e-7)
        expected = lib.hlg_expected_value_f32  # the readout, row lengths with and without tails
        expected.restype, expected.argtypes = None, _abi.TYPED_SIGNATURES["expected_value"][1]
        for num_bins in (3, 16, 51, 101):
            x, c = logits[:, :num_bins].contiguous(), atoms[:num_bins].contiguous()
            out = torch.empty(70)
            expected(x.data_ptr(), 70, num_bins, c.data_ptr(), out.data_ptr(), 1)
            torch.testing.assert_close(out.double(), _expected_ref(x, c), rtol=0, atol=1e-6)


def _peak_bytes(step: Any) -> int:
    step()  # warm
    return cpu_peak_bytes(step)


@pytest.mark.parametrize("make", [HLGaussLoss, TwoHotLoss], ids=["hl_gauss", "two_hot"])
@pytest.mark.parametrize("shape", [(32, 51), (4096, 101)])
def test_peak_memory_is_the_gradient_and_little_more(make: Any, shape: tuple[int, int]) -> None:
    """At most 1.5x the logits' bytes during forward + backward, at any size."""
    loss = make(-10.0, 10.0, shape[1])
    logits = torch.randn(*shape, requires_grad=True)
    y = 12 * torch.rand(shape[0]) - 6

    def step() -> None:
        loss(logits, y).backward()
        logits.grad = None

    peak = _peak_bytes(step)
    size = logits.numel() * logits.element_size()
    assert size <= peak <= 1.5 * size, peak / size  # the gradient itself is 1.0x


def test_create_graph_gives_gradients_that_differentiate_like_the_pure_path() -> None:
    loss = HLGaussLoss(-10.0, 10.0, 51)
    logits = torch.randn(32, 51, requires_grad=True)
    y = 8 * torch.rand(32) - 4
    v = torch.randn(32, 51)
    (expected,) = torch.autograd.grad(loss(logits, y), logits)
    (grad,) = torch.autograd.grad(loss(logits, y), logits, create_graph=True)
    torch.testing.assert_close(grad, expected, rtol=0, atol=0)  # the kernel's gradient itself
    (hvp,) = torch.autograd.grad((grad * v).sum(), logits)
    previous = native.set_enabled(False)
    try:
        (grad,) = torch.autograd.grad(loss(logits, y), logits, create_graph=True)
        (hvp_torch,) = torch.autograd.grad((grad * v).sum(), logits)
    finally:
        native.set_enabled(previous)
    torch.testing.assert_close(hvp, hvp_torch, rtol=1e-5, atol=1e-8)


def test_row_target_window_limit_is_checked() -> None:
    edges = torch.linspace(-1.0, 1.0, 302)
    logits, y = torch.zeros(3, 301), torch.zeros(3)
    with pytest.raises(ValueError, match="MAX_ROW_WINDOW"):
        native.row_target_cross_entropy(
            logits, y, "hl_gauss", edges, None, None, 1.0, False, sigma=0.5, window=301
        )
    # the loss itself takes the window-edges path for such windows, with the same result
    wide = HLGaussLoss(edges=edges, sigma=0.5)
    assert wide._window > native.MAX_ROW_WINDOW
    out = wide(logits, y)
    previous = native.set_enabled(False)
    try:
        ref = wide(logits, y)
    finally:
        native.set_enabled(previous)
    torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("factors", ["scale", "rows", "per_row"])
def test_probability_targets_are_scaled_in_the_kernel(dtype: torch.dtype, factors: str) -> None:
    """Dense probabilities with the reduction's row factors applied in C (no scaled copy)."""
    g = torch.Generator().manual_seed(12)
    n, k = 37, 51
    logits = (3 * torch.randn(n, k, generator=g)).to(dtype)
    p = torch.softmax(2 * torch.randn(n, k, generator=g), -1).to(dtype)
    r = torch.rand(n, generator=g).to(dtype)
    rows, scale, per_row = {
        "scale": (None, 0.25, False),
        "rows": (r, 1.0, False),
        "per_row": (None, 1.0, True),
    }[factors]
    factor = r if factors == "rows" else torch.full((n,), scale, dtype=dtype)
    x = logits.clone().requires_grad_()
    out = native.probs_cross_entropy(x, p, rows, scale, per_row)
    (grad,) = torch.autograd.grad(out.sum(), x)
    ref_rows, ref_grad = _ce_rows_ref(logits, factor.unsqueeze(-1) * p)  # r_n CE_n per row
    ref = ref_rows if per_row else ref_rows.sum()
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    torch.testing.assert_close(out.double(), ref, rtol=tol, atol=tol)
    torch.testing.assert_close(grad.double(), ref_grad, rtol=tol, atol=tol)
    if dtype == torch.float64:
        x64 = logits.clone().requires_grad_()
        assert torch.autograd.gradcheck(
            lambda t: native.probs_cross_entropy(t, p, rows, scale, per_row), (x64,)
        )


def test_peak_memory_of_a_probability_target_from_the_native_threshold() -> None:
    # from NATIVE_MIN_LOGITS the given probabilities are read as they are (no scaled copy);
    # below it PyTorch's log_softmax autograd is faster and keeps its log-probabilities
    n = F.NATIVE_MIN_LOGITS // 51 + 1
    logits = torch.randn(n, 51, requires_grad=True)
    p = torch.softmax(torch.randn(n, 51), -1)

    def step() -> None:
        F.cross_entropy_with_probs(logits, p).backward()
        logits.grad = None

    size = logits.numel() * logits.element_size()
    assert _peak_bytes(step) <= 1.05 * size


@pytest.mark.parametrize("kind", ["hl_gauss", "two_hot"])
@pytest.mark.parametrize("per_row", [False, True])
def test_row_target_gradcheck(kind: str, per_row: bool) -> None:
    g = torch.Generator().manual_seed(13)
    n, k = 9, 21
    x = torch.randn(n, k, generator=g, dtype=torch.float64, requires_grad=True)
    y = 6 * torch.rand(n, generator=g, dtype=torch.float64) - 3  # some beyond [-2, 2]
    support = torch.linspace(-2.0, 2.0, k + 1 if kind == "hl_gauss" else k, dtype=torch.float64)
    spacing = float(support[1] - support[0])
    rows = None if per_row else torch.rand(n, generator=g, dtype=torch.float64)

    def f(t: Tensor) -> Tensor:
        out, _ = native.row_target_cross_entropy(
            t, y, kind, support, (-2.0, spacing), rows, 1.0, per_row, sigma=0.3, window=9
        )
        return out

    assert torch.autograd.gradcheck(f, (x,))


def _expected_ref(logits: Tensor, centers: Tensor) -> Tensor:
    return torch.softmax(logits.double(), -1) @ centers.double()


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(0, 40),
    num_bins=st.integers(2, 140),
    scale=st.sampled_from([0.1, 3.0, 30.0]),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**16),
)
def test_expected_value_kernel_matches_float64(
    n: int, num_bins: int, scale: float, dtype: torch.dtype, seed: int
) -> None:
    # every row length: shorter than a vector, whole vectors, and a partial last vector
    g = torch.Generator().manual_seed(seed)
    logits = (scale * torch.randn(n, num_bins, generator=g)).to(dtype)
    centers = torch.linspace(-50.0, 150.0, num_bins, dtype=dtype)
    got = native.expected_value(logits, centers)
    assert got.shape == (n,) and got.dtype == dtype
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    torch.testing.assert_close(got.double(), _expected_ref(logits, centers), rtol=0, atol=tol * 150)


def test_expected_value_extreme_logits_behave_like_softmax() -> None:
    inf, nan = float("inf"), float("nan")
    rows = [
        [0.0, inf, 1.0],  # inf - inf: NaN, as softmax
        [nan, 0.0, 0.0],
        [-inf, 0.0, 0.0],  # weight 0
        [-inf, -inf, -inf],  # NaN, as softmax
        [1e30, -1e30, 0.0],
        [88.0, 87.0, -200.0],
    ]
    for num_bins in (3, 17):  # scalar rows and vector rows
        logits = torch.tensor(rows).repeat(1, (num_bins + 2) // 3)[:, :num_bins].contiguous()
        centers = torch.linspace(1.0, 3.0, num_bins)
        got, ref = native.expected_value(logits, centers), _expected_ref(logits, centers)
        assert torch.equal(got.isnan(), ref.isnan())
        torch.testing.assert_close(got[~got.isnan()].double(), ref[~ref.isnan()], atol=1e-6, rtol=0)


def test_expected_value_dispatch_and_gradients(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    original = native.expected_value

    def spy(logits: Tensor, centers: Tensor) -> Tensor:
        calls["n"] += 1
        return original(logits, centers)

    monkeypatch.setattr(native, "expected_value", spy)
    centers = torch.linspace(0.0, 100.0, 51)
    big = torch.randn(64, 2, 51)  # from NATIVE_EXPECTED_MIN_LOGITS
    assert big.numel() >= F.NATIVE_EXPECTED_MIN_LOGITS
    got = F.expected_value(big, centers)
    assert calls["n"] == 1 and got.shape == (64, 2)
    torch.testing.assert_close(got.double(), _expected_ref(big, centers), rtol=0, atol=2e-4)
    F.expected_value(big.to(torch.bfloat16), centers)  # computed in float32, natively
    assert calls["n"] == 2
    F.expected_value(torch.randn(1, 2, 51), centers)  # small: softmax and matmul
    assert calls["n"] == 2
    leaf = big.clone().requires_grad_()
    value = F.expected_value(leaf, centers)  # a gradient is needed: the autograd path
    assert calls["n"] == 2 and value.requires_grad
    (grad,) = torch.autograd.grad(value.sum(), leaf)
    x64 = big.double().requires_grad_()
    (ref_grad,) = torch.autograd.grad(_expected_ref(x64, centers).sum(), x64)
    torch.testing.assert_close(grad.double(), ref_grad, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        F.expected_value(leaf, centers)
    assert calls["n"] == 3


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_expected_value_threads_give_the_same_result(dtype: torch.dtype) -> None:
    logits = torch.randn(3000, 101, dtype=dtype)
    centers = torch.linspace(-10.0, 10.0, 101, dtype=dtype)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = native.expected_value(logits, centers)
        torch.set_num_threads(3)
        assert _threads.threads(logits.numel()) > 1 or native.info()["threads"] != "openmp"
        three = native.expected_value(logits, centers)
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(one, three)
