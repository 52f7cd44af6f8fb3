#!/usr/bin/env python
"""Loss speed benchmark: HL-Gauss, Two-Hot and the C51 projection.

Run ``python benchmarks/loss_speed.py`` or ``python -m benchmarks.loss_speed``; ``--quick`` (or
``HLGAUSS_QUICK=1``) is a smoke test that finishes in seconds. Writes
``benchmarks/results/loss_speed.json`` and ``loss_speed.md`` (rewritten after every suite, so a
run that is stopped keeps what it measured).

Method (no timing is ever a pass/fail test):

* **Accuracy gate first.** Before any timing, every candidate's loss and gradient on the exact
  inputs that are timed are compared with a float64 reference; a candidate that fails is not
  timed and the failure is recorded (``accuracy.passed`` is False). Our losses and the
  pure-PyTorch path (``ours_torch``, native kernels off) are also run on extreme targets
  (support ends, beyond them, +-1e30, +-inf).
* **Interleaved rounds.** For every shape and thread count, all candidates run in one process:
  warm-up, then a per-candidate repetition count calibrated to ``--block-ms``, then ``--rounds``
  rounds, each running every candidate's block once in a freshly shuffled order. A ratio is the
  median over rounds of the per-round ratio ``t(candidate) / t(reference)``, so drifts in
  machine load that last longer than a round cancel. Wall time (``perf_counter``) and the main
  thread's CPU time (``thread_time``, which excludes time the OS gave to other processes but
  also excludes intra-op worker threads when ``threads > 1``) are both recorded; the load
  average is recorded per suite.
* **Forward + backward, float32.** Each step is ``loss = f(logits, target); loss.backward();
  logits.grad = None`` (a fresh gradient each step, as ``zero_grad(set_to_none=True)`` does).
* **Peak memory.** ``tracemalloc`` does not see torch's CPU allocations, so on CPU one step is
  run under ``torch.profiler`` with ``profile_memory=True``: every allocation and free made by
  torch's CPU allocator is an event with its size; the running sum over those events, in time
  order, is the live memory the step added, and its maximum is the peak (the gradient, which
  every loss must allocate, included). Checked against analysis: one ``log_softmax`` forward +
  backward is exactly 2.0x (log-probs + gradient). On CUDA, ``max_memory_allocated``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import math
import os
import platform
import random
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import hlgauss_torch  # noqa: E402
from benchmarks._common import cpu_peak_bytes  # noqa: E402
from hlgauss_torch import HLGaussLoss, TwoHotLoss, native  # noqa: E402
from hlgauss_torch import functional as HF  # noqa: E402
from hlgauss_torch._validation import window_size  # noqa: E402

try:  # the comparison library (a dev dependency)
    import hl_gauss_pytorch  # type: ignore[import-not-found]
except Exception:  # pragma: no cover - reported in the results
    hl_gauss_pytorch = None

LO, HI = -10.0, 10.0
SIGMA_RATIO = 0.75
FULL_SHAPES: list[tuple[str, tuple[int, ...]]] = [
    ("(32, 51)", (32, 51)),
    ("(4096, 101)", (4096, 101)),
    ("(65536, 101)", (65536, 101)),
    ("(1024x18, 51)", (1024, 18, 51)),
    ("chess (1024, 128)", (1024, 128)),
]
QUICK_SHAPES: list[tuple[str, tuple[int, ...]]] = [
    ("(32, 51)", (32, 51)),
    ("(256x4, 101)", (256, 4, 101)),
]
LOOP_MAX_ROWS = 1024  # the per-row Python loop (C51) only at small batch
DENSE_MAX_ELEMS = 1 << 26  # the dense (B, K, K) C51 matrix only up to 256 MiB

# reference candidate of each family (ratios are to it), then the other references
REFERENCES = {
    "hl_gauss": ["paper", "hl_gauss_pytorch", "floor"],
    "two_hot": ["scatter_ce", "floor"],
    "c51_projection": ["rainbow_index_add", "dense_matrix", "row_loop"],
}


# ------------------------------------------------------------------------------------------
# baselines
# ------------------------------------------------------------------------------------------


class PaperHLGauss(nn.Module):
    """The paper's Appendix A listing, verbatim in torch (float32, no clipping)."""

    support: Tensor

    def __init__(self, min_value: float, max_value: float, num_bins: int, sigma: float) -> None:
        super().__init__()
        self.min_value, self.max_value, self.num_bins, self.sigma = (
            min_value,
            max_value,
            num_bins,
            sigma,
        )
        self.register_buffer(
            "support", torch.linspace(min_value, max_value, num_bins + 1, dtype=torch.float32)
        )

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        # F.cross_entropy takes classes from dim 1: flatten batch dims as a user would
        logits = logits.reshape(-1, self.num_bins)
        return F.cross_entropy(logits, self.transform_to_probs(target.reshape(-1)))

    def transform_to_probs(self, target: Tensor) -> Tensor:
        support = self.support.to(target.dtype)
        cdf_evals = torch.special.erf(
            (support - target.unsqueeze(-1))
            / (torch.sqrt(torch.tensor(2.0, dtype=target.dtype)) * self.sigma)
        )
        z = cdf_evals[..., -1] - cdf_evals[..., 0]
        bin_probs = cdf_evals[..., 1:] - cdf_evals[..., :-1]
        return bin_probs / z.unsqueeze(-1)


def two_hot_scatter_ce(logits: Tensor, target: Tensor, atoms: Tensor) -> Tensor:
    """The usual Two-Hot: dense target from two ``scatter_`` calls + ``F.cross_entropy``."""
    k = atoms.numel()
    flat = logits.reshape(-1, k)
    y = target.reshape(-1).clamp(atoms[0], atoms[-1])
    lower = (torch.bucketize(y, atoms, right=True) - 1).clamp(0, k - 2)
    z_lo, z_hi = atoms[lower], atoms[lower + 1]
    frac = ((y - z_lo) / (z_hi - z_lo)).unsqueeze(-1)
    p = torch.zeros_like(flat)
    p.scatter_(-1, lower.unsqueeze(-1), 1.0 - frac)
    p.scatter_(-1, (lower + 1).unsqueeze(-1), frac)
    return F.cross_entropy(flat, p)


def c51_dense_matrix(q: Tensor, r: Tensor, g: float, d: Tensor, z: Tensor) -> Tensor:
    """``target_i = sum_j q_j clamp(1 - |Tz_j - z_i| / dz, 0, 1)``: a (B, K, K) matrix."""
    dz = (z[-1] - z[0]) / (z.numel() - 1)
    tz = (r.unsqueeze(-1) + (g * (1.0 - d)).unsqueeze(-1) * z).clamp(z[0], z[-1])
    m = (1.0 - (tz.unsqueeze(-2) - z.unsqueeze(-1)).abs() / dz).clamp(0.0, 1.0)
    return torch.matmul(m, q.unsqueeze(-1)).squeeze(-1)


def c51_rainbow_index_add(q: Tensor, r: Tensor, g: float, d: Tensor, z: Tensor) -> Tensor:
    """The common Rainbow-style projection (flattened ``index_add_`` with an offset)."""
    b_, k = q.shape
    dz = (z[-1] - z[0]) / (k - 1)
    tz = (r.unsqueeze(-1) + (g * (1.0 - d)).unsqueeze(-1) * z).clamp(z[0], z[-1])
    b = (tz - z[0]) / dz
    lo, up = b.floor().long(), b.ceil().long()
    lo[(up > 0) & (lo == up)] -= 1
    up[(lo < (k - 1)) & (lo == up)] += 1
    m = torch.zeros_like(q)
    offset = (torch.arange(b_, device=q.device) * k).unsqueeze(1).expand(b_, k)
    m.view(-1).index_add_(0, (lo + offset).view(-1), (q * (up.to(q.dtype) - b)).view(-1))
    m.view(-1).index_add_(0, (up + offset).view(-1), (q * (b - lo.to(q.dtype))).view(-1))
    return m


def c51_row_loop(q: Tensor, r: Tensor, g: float, d: Tensor, z: Tensor) -> Tensor:
    """A per-row Python loop (the textbook algorithm, mass-conserving)."""
    b_, k = q.shape
    dz = (z[-1] - z[0]) / (k - 1)
    out = torch.zeros_like(q)
    for i in range(b_):
        tz = (r[i] + g * (1.0 - d[i]) * z).clamp(z[0], z[-1])
        b = (tz - z[0]) / dz
        lo = b.floor().long().clamp(0, k - 2)
        frac = (b - lo.to(q.dtype)).clamp(0.0, 1.0)
        out[i].index_add_(0, lo, q[i] * (1.0 - frac))
        out[i].index_add_(0, lo + 1, q[i] * frac)
    return out


def c51_reference64(q: Tensor, r: Tensor, g: float, d: Tensor, z: Tensor) -> Tensor:
    """float64 dense-matrix projection, computed in chunks of rows."""
    q, r, d, z = q.double(), r.double(), d.double(), z.double()
    out = [
        c51_dense_matrix(q[i : i + 512], r[i : i + 512], g, d[i : i + 512], z)
        for i in range(0, q.shape[0], 512)
    ]
    return torch.cat(out)


# ------------------------------------------------------------------------------------------
# inputs and candidates
# ------------------------------------------------------------------------------------------


def sigma_for(k: int) -> float:
    return SIGMA_RATIO * (HI - LO) / k


def make_inputs(shape: tuple[int, ...], device: torch.device, seed: int) -> dict[str, Tensor]:
    gen = torch.Generator().manual_seed(seed)
    logits = (torch.randn(shape, generator=gen) * 2.0).to(device)
    target = (torch.rand(shape[:-1], generator=gen) * (HI - LO) + LO).to(device)
    return {"logits": logits, "target": target}


class TorchPath(nn.Module):
    """One of our losses with the native kernels switched off: the pure-PyTorch path.

    The path is chosen in the forward (its autograd graph then fixes the backward), so
    switching around the forward is enough.
    """

    def __init__(self, loss: nn.Module) -> None:
        super().__init__()
        self.loss = loss

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        previous = native.set_enabled(False)
        try:
            return self.loss(logits, target)
        finally:
            native.set_enabled(previous)


def hl_candidates(shape: tuple[int, ...], device: torch.device) -> dict[str, nn.Module]:
    k = shape[-1]
    s = sigma_for(k)
    c: dict[str, nn.Module] = {"paper": PaperHLGauss(LO, HI, k, s)}
    if hl_gauss_pytorch is not None:
        c["hl_gauss_pytorch"] = hl_gauss_pytorch.HLGaussLoss(
            LO, HI, k, sigma=s, clamp_to_range=False, warn_out_of_range=False
        )
    c["ours"] = HLGaussLoss(LO, HI, k, sigma=s)
    c["ours_novalidate"] = HLGaussLoss(LO, HI, k, sigma=s, validate_args=False)
    c["ours_torch"] = TorchPath(HLGaussLoss(LO, HI, k, sigma=s))
    return {n: m.to(device) for n, m in c.items()}


def two_hot_candidates(shape: tuple[int, ...], device: torch.device) -> dict[str, Any]:
    k = shape[-1]
    atoms = torch.linspace(LO, HI, k, device=device)
    return {
        "scatter_ce": lambda x, y: two_hot_scatter_ce(x, y, atoms),
        "ours": TwoHotLoss(LO, HI, k).to(device),
        "ours_novalidate": TwoHotLoss(LO, HI, k, validate_args=False).to(device),
        "ours_torch": TorchPath(TwoHotLoss(LO, HI, k)).to(device),
    }


def hl_reference64(logits: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """float64 HL-Gauss (clip) cross-entropy, mean over rows, and its gradient."""
    k = logits.shape[-1]
    l64 = logits.detach().double().reshape(-1, k)
    y = target.detach().double().reshape(-1).clamp(LO, HI)
    p = PaperHLGauss(LO, HI, k, sigma_for(k)).to(l64.device).double().transform_to_probs(y)
    return _ce64(l64, p, logits.shape)


def two_hot_reference64(logits: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    k = logits.shape[-1]
    l64 = logits.detach().double().reshape(-1, k)
    z = torch.linspace(LO, HI, k, dtype=torch.float64, device=l64.device)
    y = target.detach().double().reshape(-1).clamp(LO, HI)
    pos = (y - LO) / (z[1] - z[0])
    lower = pos.floor().clamp(0, k - 2)
    frac = pos - lower
    p = torch.zeros_like(l64)
    p.scatter_add_(1, lower.long().unsqueeze(1), (1 - frac).unsqueeze(1))
    p.scatter_add_(1, lower.long().unsqueeze(1) + 1, frac.unsqueeze(1))
    return _ce64(l64, p, logits.shape)


def _ce64(l64: Tensor, p: Tensor, shape: torch.Size) -> tuple[Tensor, Tensor]:
    n = l64.shape[0]
    loss = (torch.logsumexp(l64, -1) - (p * l64).sum(-1)).mean()
    grad = (torch.softmax(l64, -1) - p) / n
    return loss, grad.reshape(shape)


def loss_and_grad(
    fn: Callable[[Tensor, Tensor], Tensor], logits: Tensor, target: Tensor
) -> tuple[Tensor, Tensor]:
    x = logits.detach().clone().requires_grad_(True)
    loss = fn(x, target)
    loss.backward()
    assert x.grad is not None
    return loss.detach(), x.grad


def extreme_targets(shape: tuple[int, ...], device: torch.device, seed: int) -> Tensor:
    k = shape[-1]
    s = sigma_for(k)
    vals = torch.tensor(
        [
            LO,
            HI,
            LO - 3 * s,
            HI + 3 * s,
            LO - 12 * s,
            HI + 12 * s,
            1e30,
            -1e30,
            math.inf,
            -math.inf,
            0.0,
            LO + 0.5 * s,
            HI - 0.5 * s,
        ]
    )
    gen = torch.Generator().manual_seed(seed + 1)
    idx = torch.randint(0, vals.numel(), shape[:-1], generator=gen)
    return vals[idx].to(device)


# ------------------------------------------------------------------------------------------
# measurement
# ------------------------------------------------------------------------------------------


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def make_step(kind: str, fn: Any, inputs: dict[str, Any]) -> Callable[[], None]:
    """A zero-argument forward+backward (or projection) step."""
    if kind == "floor":
        x = inputs["logits"].detach().clone().requires_grad_(True)
        gout = torch.full_like(x, 1.0 / max(1, x.numel() // x.shape[-1]))

        def floor_step() -> None:
            torch.log_softmax(x, -1).backward(gout)
            x.grad = None

        return floor_step
    if kind == "projection":
        args = (inputs["q"], inputs["r"], inputs["g"], inputs["d"], inputs["z"])

        def projection_step() -> None:
            fn(*args)

        return projection_step
    x = inputs["logits"].detach().clone().requires_grad_(True)
    y = inputs["target"]

    def step() -> None:
        fn(x, y).backward()
        x.grad = None

    return step


def peak_memory(step: Callable[[], None], device: torch.device) -> int | None:
    """Peak bytes allocated by torch during one call of ``step`` (see the module docstring)."""
    step()  # warm
    gc.collect()
    if device.type == "cuda":
        _sync(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        step()
        _sync(device)
        return int(torch.cuda.max_memory_allocated(device) - base)
    try:
        return cpu_peak_bytes(step)
    except Exception as exc:  # pragma: no cover - profiler internals changed
        print(f"  peak memory unavailable: {exc!r}", file=sys.stderr)
        return None


def time_block(step: Callable[[], None], reps: int, device: torch.device) -> tuple[float, float]:
    _sync(device)
    w0, c0 = time.perf_counter(), time.thread_time()
    for _ in range(reps):
        step()
    _sync(device)
    return (time.perf_counter() - w0) / reps, (time.thread_time() - c0) / reps


def run_suite(
    steps: dict[str, Callable[[], None]],
    rounds: int,
    block_s: float,
    max_reps: int,
    device: torch.device,
    rng: random.Random,
    warmup: int,
) -> dict[str, dict[str, Any]]:
    names = list(steps)
    reps: dict[str, int] = {}
    for n in names:  # warm-up and calibration
        for _ in range(warmup):
            steps[n]()
        t = min(time_block(steps[n], 1, device)[0] for _ in range(3))
        reps[n] = max(1, min(max_reps, round(block_s / max(t, 1e-9))))
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for _ in range(rounds):
            order = names[:]
            rng.shuffle(order)
            for n in order:
                w, c = time_block(steps[n], reps[n], device)
                wall[n].append(w)
                cpu[n].append(c)
            gc.collect()
    finally:
        if gc_was:
            gc.enable()
    return {n: {"wall": wall[n], "cpu": cpu[n], "reps": reps[n]} for n in names}


def _q(xs: list[float], q: float) -> float:
    s = sorted(xs)
    i = (len(s) - 1) * q
    lo, hi = math.floor(i), math.ceil(i)
    return s[lo] + (s[hi] - s[lo]) * (i - lo)


def summarise(raw: dict[str, dict[str, Any]], refs: list[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for n, r in raw.items():
        d: dict[str, Any] = {
            "reps_per_round": r["reps"],
            "rounds": len(r["wall"]),
            "median_wall_us": statistics.median(r["wall"]) * 1e6,
            "q1_wall_us": _q(r["wall"], 0.25) * 1e6,
            "q3_wall_us": _q(r["wall"], 0.75) * 1e6,
            "median_cpu_us": statistics.median(r["cpu"]) * 1e6,
            "ratio": {},
        }
        for ref in refs:
            if ref not in raw:
                continue
            rw = [a / b for a, b in zip(r["wall"], raw[ref]["wall"])]
            rc = [a / b for a, b in zip(r["cpu"], raw[ref]["cpu"]) if b > 0]
            d["ratio"][ref] = {
                "wall": statistics.median(rw),
                "wall_q1": _q(rw, 0.25),
                "wall_q3": _q(rw, 0.75),
                "cpu": statistics.median(rc) if rc else None,
            }
        out[n] = d
    return out


# ------------------------------------------------------------------------------------------
# accuracy gate
# ------------------------------------------------------------------------------------------

LOSS_RTOL = 1e-5
GRAD_RTOL = 2e-5  # max |g - g64| / max |g64|
# float32 atom positions b = (Tz - z0) / dz near b ~ K carry an ulp of ~1e-5 (K = 101), and the
# interpolation weights inherit it: 5e-5 leaves room for that, not for a lost or misplaced mass
PROJ_ATOL = 5e-5


def gate_family(
    family: str,
    label: str,
    shape: tuple[int, ...],
    cands: dict[str, Any],
    inputs: dict[str, Any],
    device: torch.device,
    seed: int,
) -> tuple[list[dict[str, Any]], set[str]]:
    checks: list[dict[str, Any]] = []
    failed: set[str] = set()
    if family == "c51_projection":
        ref = c51_reference64(inputs["q"], inputs["r"], inputs["g"], inputs["d"], inputs["z"])
        for n, fn in cands.items():
            out = fn(inputs["q"], inputs["r"], inputs["g"], inputs["d"], inputs["z"])
            err = float((out.double() - ref).abs().max())
            mass = float((out.double().sum(-1) - 1).abs().max())
            ok = bool(math.isfinite(err) and err <= PROJ_ATOL and mass <= PROJ_ATOL)
            checks.append(
                {
                    "family": family,
                    "shape": label,
                    "candidate": n,
                    "kind": "random",
                    "max_abs_err": err,
                    "mass_err": mass,
                    "passed": ok,
                }
            )
            if not ok:
                failed.add(n)
        return checks, failed
    ref_fn = hl_reference64 if family == "hl_gauss" else two_hot_reference64
    l64, g64 = ref_fn(inputs["logits"], inputs["target"])
    gscale = float(g64.abs().max())
    for n, fn in cands.items():
        loss, grad = loss_and_grad(fn, inputs["logits"], inputs["target"])
        le = abs(float(loss) - float(l64)) / max(1.0, abs(float(l64)))
        ge = float((grad.double() - g64).abs().max()) / gscale
        ok = bool(math.isfinite(le) and math.isfinite(ge) and le <= LOSS_RTOL and ge <= GRAD_RTOL)
        checks.append(
            {
                "family": family,
                "shape": label,
                "candidate": n,
                "kind": "random",
                "loss_rel_err": le,
                "grad_rel_err": ge,
                "passed": ok,
            }
        )
        if not ok:
            failed.add(n)
    # robustness on extreme targets: gating for ours (both paths), informative for the rest
    ty = extreme_targets(shape, device, seed)
    l64, g64 = ref_fn(inputs["logits"], ty)
    gscale = float(g64.abs().max())
    for n, fn in cands.items():
        gating = n.startswith("ours")
        try:
            loss, grad = loss_and_grad(fn, inputs["logits"], ty)
            le = abs(float(loss) - float(l64)) / max(1.0, abs(float(l64)))
            ge = float((grad.double() - g64).abs().max()) / gscale
            finite = bool(torch.isfinite(loss)) and bool(torch.isfinite(grad).all())
        except Exception as exc:  # a baseline may refuse infinite targets
            le = ge = float("nan")
            finite = False
            print(f"  {n}: extreme targets raised {exc!r}", file=sys.stderr)
        ok = bool(finite and le <= LOSS_RTOL and ge <= GRAD_RTOL)
        checks.append(
            {
                "family": family,
                "shape": label,
                "candidate": n,
                "kind": "extreme_targets",
                "gating": gating,
                "finite": finite,
                "loss_rel_err": le,
                "grad_rel_err": ge,
                "passed": ok,
            }
        )
        if gating and not ok:
            failed.add(n)
    return checks, failed


# ------------------------------------------------------------------------------------------
# reporting
# ------------------------------------------------------------------------------------------


def machine_info(device: torch.device) -> dict[str, Any]:
    info: dict[str, Any] = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "torch_num_threads_default": torch.get_num_threads(),
        "hlgauss_torch": hlgauss_torch.__version__,
        "hl_gauss_pytorch": getattr(hl_gauss_pytorch, "__version__", None),
        "device": str(device),
    }
    try:
        from importlib.metadata import version

        info["hl_gauss_pytorch"] = version("hl-gauss-pytorch")
        info["numpy"] = version("numpy")
    except Exception:
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu_model"] = line.split(":", 1)[1].strip()
                    break
        info["avx512"] = "avx512f" in open("/proc/cpuinfo").read()
    except OSError:
        pass
    try:
        info["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    except Exception:
        pass
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
    try:
        info["git_commit"] = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=5
            ).stdout.strip()
            or None
        )
        info["git_dirty"] = bool(
            subprocess.run(
                ["git", "status", "--porcelain", "hlgauss_torch"],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=5,
            ).stdout.strip()
        )
    except Exception:
        pass
    return info


GOAL_SHAPES_2_5X = ["(4096, 101)", "(65536, 101)", "(1024x18, 51)"]


def evaluate_goals(res: dict[str, Any], candidate: str, threads: int = 1) -> list[dict[str, Any]]:
    """Issue 4's goals for ``candidate`` from wall-time ratios at ``threads`` (never tested)."""
    goals: list[dict[str, Any]] = []
    rows = [r for r in res["timings"] if r["family"] == "hl_gauss" and r["threads"] == threads]
    mem = {
        (m["shape"], m["candidate"]): m["multiple"]
        for m in res["memory"]
        if m["family"] == "hl_gauss"
    }
    for r in rows:
        c = r["candidates"].get(candidate)
        if c is None:
            continue
        rp = c["ratio"].get("paper", {}).get("wall")
        rh = c["ratio"].get("hl_gauss_pytorch", {}).get("wall")
        rf = c["ratio"].get("floor", {}).get("wall")
        if r["shape"] in GOAL_SHAPES_2_5X and rp is not None:
            goals.append(
                {
                    "goal": "<= 0.4x paper (2.5x faster)",
                    "shape": r["shape"],
                    "value": rp,
                    "met": rp <= 0.4,
                }
            )
        if r["shape"] == "(32, 51)" and rp is not None:
            goals.append(
                {"goal": "<= 1.0x paper", "shape": r["shape"], "value": rp, "met": rp <= 1.0}
            )
        if rh is not None:
            goals.append(
                {
                    "goal": "<= 1/3 hl-gauss-pytorch",
                    "shape": r["shape"],
                    "value": rh,
                    "met": rh <= 1 / 3,
                }
            )
        if rf is not None:
            goals.append(
                {
                    "goal": "<= 3x log_softmax floor",
                    "shape": r["shape"],
                    "value": rf,
                    "met": rf <= 3.0,
                }
            )
        m = mem.get((r["shape"], candidate))
        if m is not None:
            goals.append(
                {
                    "goal": "peak memory <= 1.5x logits",
                    "shape": r["shape"],
                    "value": m,
                    "met": m <= 1.5,
                }
            )
    return goals


def _fmt_ratio(c: dict[str, Any] | None, ref: str) -> str:
    if c is None or ref not in c["ratio"]:
        return "–"
    r = c["ratio"][ref]
    cpu = f" ({r['cpu']:.2f})" if r.get("cpu") is not None else ""
    return f"{r['wall']:.2f}{cpu}"


def write_reports(res: dict[str, Any], out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    cands = ("ours", "ours_novalidate", "ours_torch")
    res["goals"] = {c: evaluate_goals(res, c) for c in cands}  # 1 thread, the setting
    counts = sorted({r["threads"] for r in res["timings"]})
    res["goals_by_threads"] = {t: {c: evaluate_goals(res, c, t) for c in cands} for t in counts}
    tmp = out_dir / "loss_speed.json.tmp"
    tmp.write_text(json.dumps(res, indent=1, default=float))
    tmp.replace(out_dir / "loss_speed.json")
    (out_dir / "loss_speed.md").write_text(markdown(res))


def markdown(res: dict[str, Any]) -> str:  # noqa: C901 - one flat report layout
    m = res["meta"]
    lines = [
        "# Loss speed",
        "",
        f"Generated by `python benchmarks/loss_speed.py{' --quick' if m['quick'] else ''}` on "
        f"{m['started']} "
        f"({'finished' if res['finished'] else 'partial: still running or stopped'}).",
        f"Machine: {m['machine'].get('cpu_model', m['machine'].get('processor'))}, "
        f"{m['machine']['cpu_count']} cores, device `{m['machine']['device']}`; torch "
        f"{m['machine']['torch']}, hlgauss-torch {m['machine']['hlgauss_torch']}, "
        f"hl-gauss-pytorch {m['machine'].get('hl_gauss_pytorch')}. "
        f"Load average at start: {m['loadavg_start']}.",
        "",
        f"Forward + backward, float32, support [{LO:g}, {HI:g}], sigma = {SIGMA_RATIO} bin "
        f"widths (all HL-Gauss candidates use the same edges and sigma), targets uniform on the "
        f"support. {m['rounds']} interleaved rounds per shape and thread count, shuffled order; "
        "each cell is the **median over rounds of the per-round ratio** to the reference, wall "
        "time first and main-thread CPU time in parentheses (with 2 threads the CPU time misses "
        "the worker thread). Lower is better. The machine is shared with other developers' test "
        "runs, so absolute times are noisy and only the interleaved ratios are comparable; "
        "expect ±10-15 % between runs.",
        "",
        f"Accuracy gate (float64 reference, before any timing): "
        f"**{'passed' if res['accuracy']['passed'] else 'FAILED'}**"
        + (
            f" — failed: {', '.join(sorted(set(res['accuracy']['failed'])))}"
            if res["accuracy"]["failed"]
            else ""
        )
        + ".",
        "",
    ]
    fam_titles = {
        "hl_gauss": "HL-Gauss",
        "two_hot": "Two-Hot",
        "c51_projection": "C51 projection (forward only, no gradient)",
    }
    for fam, refs in REFERENCES.items():
        rows = [r for r in res["timings"] if r["family"] == fam]
        if not rows:
            continue
        lines += [f"## {fam_titles[fam]}", ""]
        for threads in sorted({r["threads"] for r in rows}):
            trs = [r for r in rows if r["threads"] == threads]
            cands: list[str] = []
            for r in trs:
                cands += [c for c in r["candidates"] if c not in cands]
            for ref in refs:
                if not any(ref in r["candidates"] for r in trs):
                    continue
                lines += [
                    f"### {threads} thread{'s' if threads > 1 else ''}: ratio to `{ref}`",
                    "",
                    "| shape | `"
                    + ref
                    + "` µs | "
                    + " | ".join(f"`{c}`" for c in cands)
                    + " | load |",
                    "|---|---:|" + "---:|" * len(cands) + "---|",
                ]
                for r in trs:
                    base = r["candidates"].get(ref)
                    bus = f"{base['median_wall_us']:.1f}" if base else "–"
                    cells = [_fmt_ratio(r["candidates"].get(c), ref) for c in cands]
                    lines.append(
                        f"| {r['shape']} | {bus} | "
                        + " | ".join(cells)
                        + f" | {r['loadavg'][0]:.2f} |"
                    )
                lines.append("")
            lines += [
                f"Median wall µs per call ({threads} thread{'s' if threads > 1 else ''}):",
                "",
                "| shape | " + " | ".join(f"`{c}`" for c in cands) + " |",
                "|---|" + "---:|" * len(cands),
            ]
            for r in trs:
                lines.append(
                    f"| {r['shape']} | "
                    + " | ".join(
                        f"{r['candidates'][c]['median_wall_us']:.1f}"
                        if c in r["candidates"]
                        else "–"
                        for c in cands
                    )
                    + " |"
                )
            lines.append("")
    mem = res["memory"]
    if mem:
        lines += [
            "## Peak memory during forward + backward (multiple of the logits' bytes)",
            "",
            "Allocation events from `torch.profiler(profile_memory=True)`; the gradient "
            "(1.0x) is included; `floor` (log_softmax forward + backward) is 2.0x by "
            "construction (log-probs + gradient).",
            "",
        ]
        for fam in ("hl_gauss", "two_hot"):
            fm = [x for x in mem if x["family"] == fam]
            if not fm:
                continue
            cands = list(dict.fromkeys(x["candidate"] for x in fm))
            shapes = list(dict.fromkeys(x["shape"] for x in fm))
            lines += [
                f"{fam_titles[fam]}:",
                "",
                "| shape | " + " | ".join(f"`{c}`" for c in cands) + " |",
                "|---|" + "---:|" * len(cands),
            ]
            for s in shapes:
                vals = {x["candidate"]: x["multiple"] for x in fm if x["shape"] == s}
                lines.append(
                    f"| {s} | "
                    + " | ".join(
                        f"{vals[c]:.2f}" if vals.get(c) is not None else "–" for c in cands
                    )
                    + " |"
                )
            lines.append("")
        fm = [x for x in mem if x["family"] == "c51_projection"]
        if fm:
            cands = list(dict.fromkeys(x["candidate"] for x in fm))
            shapes = list(dict.fromkeys(x["shape"] for x in fm))
            lines += [
                "C51 projection (multiple of the (B, K) probabilities' bytes):",
                "",
                "| shape | " + " | ".join(f"`{c}`" for c in cands) + " |",
                "|---|" + "---:|" * len(cands),
            ]
            for s in shapes:
                vals = {x["candidate"]: x["multiple"] for x in fm if x["shape"] == s}
                lines.append(
                    f"| {s} | "
                    + " | ".join(
                        f"{vals[c]:.2f}" if vals.get(c) is not None else "–" for c in cands
                    )
                    + " |"
                )
            lines.append("")
    by_threads = res.get("goals_by_threads") or ({1: res["goals"]} if res.get("goals") else {})
    for threads, goal_sets in by_threads.items():
        plural = "thread" if int(threads) == 1 else "threads"
        lines += [f"## Issue 4 goals ({threads} {plural}, wall-time ratios; never tested)", ""]
        for cand, goals in goal_sets.items():
            if not goals:
                continue
            met = sum(g["met"] for g in goals)
            lines += [
                f"`{cand}`: {met}/{len(goals)} met. Missed: "
                + (
                    ", ".join(
                        f"{g['goal']} at {g['shape']} ({g['value']:.2f})"
                        for g in goals
                        if not g["met"]
                    )
                    or "none"
                ),
                "",
            ]
    lines += [
        "## Accuracy gate",
        "",
        "| family | shape | candidate | targets | loss rel. err | grad rel. err | passed |",
        "|---|---|---|---|---:|---:|---|",
    ]
    for c in res["accuracy"]["checks"]:
        if c["family"] == "c51_projection":
            lines.append(
                f"| {c['family']} | {c['shape']} | `{c['candidate']}` | random | "
                f"{c['max_abs_err']:.1e} (abs) | mass {c['mass_err']:.1e} | "
                f"{c['passed']} |"
            )
        else:
            tag = c["kind"] + ("" if c.get("gating", True) else " (informative)")
            lines.append(
                f"| {c['family']} | {c['shape']} | `{c['candidate']}` | {tag} | "
                f"{c['loss_rel_err']:.1e} | {c['grad_rel_err']:.1e} | {c['passed']} |"
            )
    lines.append("")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument(
        "--quick",
        action="store_true",
        default=os.environ.get("HLGAUSS_QUICK", "") not in ("", "0"),
        help="smoke test: small shapes, few rounds (also HLGAUSS_QUICK=1)",
    )
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto")
    p.add_argument("--threads", default=None, help="comma-separated, default 1,2 (CPU only)")
    p.add_argument("--rounds", type=int, default=None)
    p.add_argument("--block-ms", type=float, default=None, help="target ms per timed block")
    p.add_argument("--families", default="hl_gauss,two_hot,c51_projection")
    p.add_argument("--shapes", default=None, help="labels to keep, ';'-separated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument(
        "--render", metavar="JSON", default=None, help="rewrite the reports of a saved run"
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:  # noqa: C901 - linear script
    a = parse_args(argv)
    if a.render:
        saved = json.loads(Path(a.render).read_text())
        write_reports(saved, Path(a.render).parent)
        return saved
    if a.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(a.device)
    quick = bool(a.quick)
    shapes = QUICK_SHAPES if quick else FULL_SHAPES
    if a.shapes:
        keep = set(a.shapes.split(";"))
        shapes = [s for s in shapes if s[0] in keep]
    rounds = a.rounds or (3 if quick else 31)
    block_s = (a.block_ms or (1.0 if quick else 15.0)) / 1e3
    max_reps = 20 if quick else 1000
    warmup = 2 if quick else 5
    if device.type == "cuda":
        threads_list = [torch.get_num_threads()]
    else:
        threads_list = [int(t) for t in (a.threads or ("1" if quick else "1,2")).split(",")]
    families = a.families.split(",")
    out_dir = Path(a.out)
    rng = random.Random(a.seed)
    t_start = time.perf_counter()

    res: dict[str, Any] = {
        "meta": {
            "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "quick": quick,
            "rounds": rounds,
            "block_ms": block_s * 1e3,
            "threads": threads_list,
            "seed": a.seed,
            "support": [LO, HI],
            "sigma_ratio": SIGMA_RATIO,
            "dtype": "float32",
            "loadavg_start": list(os.getloadavg()),
            "machine": machine_info(device),
            "argv": sys.argv[1:],
            "shapes": {label: list(s) for label, s in shapes},
            "window_bins": {
                label: window_size(sigma_for(s[-1]), (HI - LO) / s[-1], s[-1])
                for label, s in shapes
            },
            "dense_max_logits": hlgauss_torch._backend.THRESHOLDS["DENSE_MAX_LOGITS"],
            "native": native.info(),
            "notes": "ratio = median over rounds of t(candidate)/t(reference) in the same round; "
            "wall = perf_counter, cpu = thread_time of the main thread",
        },
        "accuracy": {"passed": True, "failed": [], "checks": []},
        "memory": [],
        "timings": [],
        "finished": False,
    }

    # ---- build everything and run the accuracy gate before any timing -----------------------
    torch.set_num_threads(threads_list[0])
    suites: list[dict[str, Any]] = []
    for label, shape in shapes:
        k = shape[-1]
        base = make_inputs(shape, device, a.seed)
        if "hl_gauss" in families:
            suites.append(
                {
                    "family": "hl_gauss",
                    "label": label,
                    "shape": shape,
                    "cands": hl_candidates(shape, device),
                    "inputs": base,
                }
            )
        if "two_hot" in families:
            suites.append(
                {
                    "family": "two_hot",
                    "label": label,
                    "shape": shape,
                    "cands": two_hot_candidates(shape, device),
                    "inputs": base,
                }
            )
        if "c51_projection" in families:
            rows = math.prod(shape[:-1])
            gen = torch.Generator().manual_seed(a.seed + 2)
            q = torch.softmax(torch.randn(rows, k, generator=gen) * 2, -1).to(device)
            r = (torch.randn(rows, generator=gen) * 2).to(device)
            d = (torch.rand(rows, generator=gen) < 0.1).float().to(device)
            z = torch.linspace(LO, HI, k, device=device)
            inputs = {"q": q, "r": r, "g": 0.99, "d": d, "z": z}
            cands: dict[str, Any] = {
                "ours": lambda q, r, g, d, z: HF.categorical_projection(q, r, g, d, z),
                "rainbow_index_add": c51_rainbow_index_add,
            }
            if rows * k * k <= DENSE_MAX_ELEMS:
                cands["dense_matrix"] = c51_dense_matrix
            if rows <= LOOP_MAX_ROWS:
                cands["row_loop"] = c51_row_loop
            suites.append(
                {
                    "family": "c51_projection",
                    "label": label,
                    "shape": (rows, k),
                    "cands": cands,
                    "inputs": inputs,
                }
            )
    print(f"accuracy gate on {device} ...", flush=True)
    for s in suites:
        checks, failed = gate_family(
            s["family"], s["label"], s["shape"], s["cands"], s["inputs"], device, a.seed
        )
        res["accuracy"]["checks"] += checks
        for n in failed:
            res["accuracy"]["failed"].append(f"{s['family']}:{n}@{s['label']}")
        s["failed"] = failed
    res["accuracy"]["passed"] = not res["accuracy"]["failed"]
    print(
        "accuracy gate "
        + ("passed" if res["accuracy"]["passed"] else f"FAILED: {res['accuracy']['failed']}"),
        flush=True,
    )
    write_reports(res, out_dir)

    # ---- steps, peak memory (1 thread) ------------------------------------------------------
    for s in suites:
        kind = "projection" if s["family"] == "c51_projection" else "loss"
        steps = {
            n: make_step(kind, fn, s["inputs"])
            for n, fn in s["cands"].items()
            if n not in s["failed"]
        }
        if s["family"] != "c51_projection":
            steps["floor"] = make_step("floor", None, s["inputs"])
            nbytes = s["inputs"]["logits"].numel() * s["inputs"]["logits"].element_size()
        else:
            nbytes = s["inputs"]["q"].numel() * s["inputs"]["q"].element_size()
        s["steps"] = steps
        for n, st in steps.items():
            if n == "row_loop":
                continue
            pk = peak_memory(st, device)
            res["memory"].append(
                {
                    "family": s["family"],
                    "shape": s["label"],
                    "candidate": n,
                    "peak_bytes": pk,
                    "reference_bytes": nbytes,
                    "multiple": None if pk is None else pk / nbytes,
                }
            )
    write_reports(res, out_dir)

    # ---- timing --------------------------------------------------------------------------
    for threads in threads_list:
        if device.type == "cpu":
            torch.set_num_threads(threads)
        for s in suites:
            la0 = os.getloadavg()
            t0 = time.perf_counter()
            raw = run_suite(s["steps"], rounds, block_s, max_reps, device, rng, warmup)
            summ = summarise(raw, REFERENCES[s["family"]])
            res["timings"].append(
                {
                    "family": s["family"],
                    "shape": s["label"],
                    "dims": list(s["shape"]),
                    "threads": threads,
                    "loadavg": list(os.getloadavg()),
                    "loadavg_before": list(la0),
                    "seconds": time.perf_counter() - t0,
                    "candidates": summ,
                }
            )
            ref = REFERENCES[s["family"]][0]
            brief = ", ".join(
                f"{n} {c['ratio'][ref]['wall']:.2f}" for n, c in summ.items() if ref in c["ratio"]
            )
            print(f"[{threads}t] {s['family']:>15} {s['label']:>18}: vs {ref}: {brief}", flush=True)
            write_reports(res, out_dir)

    res["finished"] = True
    res["meta"]["seconds"] = time.perf_counter() - t_start
    res["meta"]["loadavg_end"] = list(os.getloadavg())
    write_reports(res, out_dir)
    print(
        f"wrote {out_dir / 'loss_speed.json'} and {out_dir / 'loss_speed.md'} "
        f"({res['meta']['seconds']:.0f} s)"
    )
    return res


if __name__ == "__main__":
    main()
