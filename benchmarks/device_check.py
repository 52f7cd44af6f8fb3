#!/usr/bin/env python
"""Device check: correctness, compile, autocast, host syncs, DQN training and loss timings.

Run ``python -m benchmarks.device_check`` on a CUDA machine (a few minutes); ``--quick`` (or
``HLGAUSS_QUICK=1``) is a smoke test with tiny budgets. Without CUDA it runs the same checks
on the CPU (both the native and the pure-PyTorch path) and skips the CUDA-only ones, saying
so. A full run on CUDA writes ``benchmarks/results/device_check.{json,md}``; every other run
writes ``device_check_quick.{json,md}`` (not tracked). The exit status is 1 if a check fails.

Checks, each recorded with its status (``pass``, ``fail`` or ``skipped`` and why):

* **accuracy**: representative loss cases (HL-Gauss clip and truncate, Two-Hot, C51's
  cross-entropy; float32, bfloat16 and float64 logits; ``(B, K)`` and ``(B, T, K)``;
  contiguous and transposed; every reduction; weight and mask; sizes on both sides of the
  dense/window threshold), the readout and C51's projection, each against a float64
  reference written here from the maths (the projection's from ``loss_speed``).
* **compile**: ``torch.compile(fullgraph=True)`` of each loss's forward + backward and of the
  readout, against eager (inductor; the quick mode traces with the ``eager`` backend).
* **autocast**: a linear head under ``torch.autocast(dtype=torch.bfloat16)``: a float32 loss
  equal to the float32 computation on the same bfloat16 logits, finite weight gradients.
* **no_sync** (CUDA only): a training step (loss with ``validate_args=False``, backward, SGD
  step, readout) under ``torch.cuda.set_sync_debug_mode("error")``: no host sync.
* **dqn**: ``HLGaussDQN`` on CartPole-v1 for a few thousand steps on the device.
* **timing**: forward + backward of HL-Gauss against the paper's Appendix A formulation and
  ``hl-gauss-pytorch`` (when installed), Two-Hot against the usual scatter + cross-entropy;
  the candidates and the interleaved-rounds timer are ``benchmarks/loss_speed.py``'s, so a
  ratio is the median over rounds of per-round ratios measured in this one run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import random
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import loss_speed  # noqa: E402
from benchmarks._common import environment, quick_mode  # noqa: E402
from hlgauss_torch import C51Loss, HLGaussLoss, TwoHotLoss, native  # noqa: E402
from hlgauss_torch import functional as HF  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
LO, HI = -10.0, 10.0
TOL = {torch.float32: (2e-5, 3e-5), torch.float64: (1e-10, 1e-10), torch.bfloat16: (1e-4, 2e-2)}

# ------------------------------------------------------------------------------------------
# float64 references, from the maths (nothing of the library's but its buffers)
# ------------------------------------------------------------------------------------------


def _normal_mass(a: Tensor, b: Tensor) -> Tensor:
    """``Phi(b) - Phi(a)`` for standardised ``a <= b``, from the side away from the mean."""
    r2 = math.sqrt(2.0)
    upper = 0.5 * (torch.erfc(a / r2) - torch.erfc(b / r2))
    lower = 0.5 * (torch.erfc(-b / r2) - torch.erfc(-a / r2))
    middle = 1.0 - 0.5 * torch.erfc(-a / r2) - 0.5 * torch.erfc(b / r2)
    return torch.where(a >= 0, upper, torch.where(b <= 0, lower, middle))


def ref_hl_gauss(y: Tensor, edges: Tensor, sigma: float, out_of_range: str) -> Tensor:
    y, e = y.double(), edges.double()
    if out_of_range == "clip":
        y = y.clamp(e[0], e[-1])
    x = (e - y.unsqueeze(-1)) / sigma
    p = _normal_mass(x[..., :-1], x[..., 1:])
    return p / p.sum(-1, keepdim=True)


def ref_two_hot(y: Tensor, atoms: Tensor) -> Tensor:
    z = atoms.double()
    y = y.double().clamp(z[0], z[-1])
    lower = (torch.searchsorted(z, y.contiguous(), right=True) - 1).clamp(0, z.numel() - 2)
    frac = (y - z[lower]) / (z[lower + 1] - z[lower])
    p = torch.zeros(*y.shape, z.numel(), dtype=torch.float64, device=y.device)
    p.scatter_(-1, lower.unsqueeze(-1), (1 - frac).unsqueeze(-1))
    p.scatter_add_(-1, (lower + 1).unsqueeze(-1), frac.unsqueeze(-1))
    return p


def ref_loss(
    logits: Tensor, p: Tensor, reduction: str, weight: Tensor | None, mask: Tensor | None
) -> Tensor:
    """Cross-entropy ``logsumexp(l) - sum p l`` in float64, reduced as the losses document.

    A weighted mean divides by the element count (the ``True`` elements under a mask).
    """
    ce = torch.logsumexp(logits, -1) - (p * logits).sum(-1)
    w = torch.ones_like(ce) if weight is None else weight.double()
    if mask is not None:
        w = torch.where(mask, w, torch.zeros_like(w))
        ce = torch.where(mask, ce, torch.zeros_like(ce))
    if reduction == "none":
        return ce * w
    total = (ce * w).sum()
    if reduction == "sum":
        return total
    return total / (mask.sum() if mask is not None else ce.numel())  # weights do not divide


# ------------------------------------------------------------------------------------------
# cases
# ------------------------------------------------------------------------------------------

# (name, loss, batch shape, K, layout, reduction, extras, logits dtype)
CASES: list[tuple[str, str, tuple[int, ...], int, str, str, str, torch.dtype]] = [
    ("hl_gauss (32, 51) mean", "hl_gauss", (32,), 51, "contiguous", "mean", "", torch.float32),
    ("hl_gauss (2048, 51) sum", "hl_gauss", (2048,), 51, "contiguous", "sum", "", torch.float32),
    ("hl_gauss (4096, 101) none", "hl_gauss", (4096,), 101, "contiguous", "none", "",
     torch.float32),
    ("hl_gauss (16, 8, 51) weight+mask", "hl_gauss", (16, 8), 51, "contiguous", "mean",
     "weight,mask", torch.float32),
    ("hl_gauss truncate (256, 51)", "hl_gauss_truncate", (256,), 51, "contiguous", "mean", "",
     torch.float32),
    ("hl_gauss (64, 51) bf16", "hl_gauss", (64,), 51, "contiguous", "mean", "", torch.bfloat16),
    ("hl_gauss (2048, 51) transposed", "hl_gauss", (2048,), 51, "transposed", "mean", "",
     torch.float32),
    ("two_hot (32, 51) mean", "two_hot", (32,), 51, "contiguous", "mean", "", torch.float32),
    ("two_hot (2048, 101) sum transposed", "two_hot", (2048,), 101, "transposed", "sum", "",
     torch.float32),
    ("two_hot (64, 51) float64", "two_hot", (64,), 51, "contiguous", "none", "", torch.float64),
    ("c51 (32, 51) mean", "c51", (32,), 51, "contiguous", "mean", "", torch.float32),
    ("c51 (1024, 51) sum weight", "c51", (1024,), 51, "contiguous", "sum", "weight",
     torch.float32),
]  # fmt: skip


def _module(kind: str, k: int, reduction: Any) -> Any:
    if kind.startswith("hl_gauss"):
        oor: Any = "truncate" if kind.endswith("truncate") else "clip"
        return HLGaussLoss(LO, HI, k, reduction=reduction, out_of_range=oor)
    if kind == "two_hot":
        return TwoHotLoss(LO, HI, k, reduction=reduction)
    return C51Loss(LO, HI, k, reduction=reduction)


def _layout(x: Tensor, layout: str) -> Tensor:
    """``x`` as it is, or the same values stored column-major (``(K, N).t()``)."""
    if layout == "transposed" and x.ndim == 2:
        return x.t().contiguous().t()
    return x


def _case_inputs(
    batch: tuple[int, ...], k: int, kind: str, device: torch.device, seed: int
) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(*batch, k, generator=g) * 2.0
    if kind == "c51":
        target = torch.softmax(torch.randn(*batch, k, generator=g) * 2.0, -1)
    else:  # inside, at and beyond the support (a few sigma for truncate's reference)
        target = torch.rand(batch, generator=g) * (HI - LO + 4.0) + LO - 2.0
        flat = target.view(-1)
        flat[:4] = torch.tensor([LO, HI, LO - 1.0, HI + 1.0])[: flat.numel()]
    return logits.to(device), target.to(device)


def _errors(out: Tensor, grad: Tensor, ref: Tensor, ref_grad: Tensor) -> tuple[float, float]:
    loss_err = float((out.double() - ref).abs().max() / ref.abs().max().clamp_min(1e-30))
    grad_err = float((grad.double() - ref_grad).abs().max() / ref_grad.abs().max().clamp_min(1e-30))
    return loss_err, grad_err


def _run_case(case: tuple[Any, ...], device: torch.device, seed: int) -> dict[str, Any]:
    name, kind, batch, k, layout, reduction, extras, dtype = case
    module = _module(kind, k, reduction).to(device)
    logits, target = _case_inputs(batch, k, kind, device, seed)
    g = torch.Generator().manual_seed(seed + 1)
    weight = torch.rand(batch, generator=g).to(device) if "weight" in extras else None
    mask = (torch.rand(batch, generator=g) > 0.2).to(device) if "mask" in extras else None
    x = _layout(logits.to(dtype), layout).requires_grad_(True)
    out = module(x, _layout(target, layout), weight=weight, mask=mask)
    (grad,) = torch.autograd.grad(out.sum(), x)
    l64 = x.detach().double().requires_grad_(True)
    if kind == "c51":
        p = target.double()
    elif kind == "two_hot":
        p = ref_two_hot(target, module.centers)
    else:
        p = ref_hl_gauss(target, module.edges, module.sigma, module.out_of_range)
    ref = ref_loss(l64, p, reduction, weight, mask)
    (ref_grad,) = torch.autograd.grad(ref.sum(), l64)
    loss_err, grad_err = _errors(out.detach(), grad, ref.detach(), ref_grad)
    loss_tol, grad_tol = TOL[dtype]
    ok = out.dtype in (torch.float32, torch.float64) and loss_err <= loss_tol
    ok = ok and grad_err <= grad_tol and bool(torch.isfinite(grad).all())
    return {
        "case": name,
        "passed": ok,
        "loss_rel_err": loss_err,
        "grad_rel_err": grad_err,
        "tol": [loss_tol, grad_tol],
        "out_dtype": str(out.dtype).replace("torch.", ""),
    }


def _readout_cases(device: torch.device) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    g = torch.Generator().manual_seed(7)
    for shape in ((32, 51), (64, 18, 51), (8192, 51)):
        loss = HLGaussLoss(LO, HI, 51).to(device)
        logits = (torch.randn(shape, generator=g) * 3).to(device)
        with torch.no_grad():
            value = loss.value_from_logits(logits)
        ref = torch.softmax(logits.double(), -1) @ loss.centers.double()
        err = float((value.double() - ref).abs().max() / (HI - LO))
        rows.append({"case": f"value {shape}", "passed": err <= 1e-6, "abs_err_over_range": err})
    n, k = 4096, 51
    q = torch.softmax(torch.randn(n, k, generator=g) * 2, -1).to(device)
    r = (torch.randn(n, generator=g) * 5).to(device)
    d = (torch.rand(n, generator=g) < 0.1).float().to(device)
    z = torch.linspace(LO, HI, k, device=device)
    out = HF.categorical_projection(q, r, 0.99, d, z)
    ref = loss_speed.c51_reference64(q, r, 0.99, d, z)
    err = float((out.double() - ref).abs().max())
    rows.append(
        {"case": f"c51 projection ({n}, {k})", "passed": err <= loss_speed.PROJ_ATOL, "err": err}
    )
    return rows


@contextlib.contextmanager
def _backend(name: str) -> Iterator[None]:
    previous = native.set_enabled(name == "native")
    try:
        yield
    finally:
        native.set_enabled(previous)


def _backends(device: torch.device) -> list[str]:
    return ["native", "pytorch"] if device.type == "cpu" and native.available() else ["pytorch"]


def check_accuracy(device: torch.device, quick: bool) -> dict[str, Any]:
    rows = []
    for backend in _backends(device):
        with _backend(backend):
            for i, case in enumerate(CASES):
                rows.append({"backend": backend, **_run_case(case, device, seed=100 + i)})
            rows += [{"backend": backend, **r} for r in _readout_cases(device)]
    return {"passed": all(r["passed"] for r in rows), "cases": rows}


# ------------------------------------------------------------------------------------------
# torch.compile, autocast, host syncs
# ------------------------------------------------------------------------------------------


def _loss_fns(device: torch.device, k: int = 51) -> dict[str, Any]:
    return {
        "hl_gauss": HLGaussLoss(LO, HI, k, validate_args=False).to(device),
        "two_hot": TwoHotLoss(LO, HI, k, validate_args=False).to(device),
        "c51": C51Loss(LO, HI, k).to(device),
    }


def _loss_and_grad(fn: Any, logits: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    x = logits.detach().clone().requires_grad_(True)
    out = fn(x, target)
    out.backward()  # the compiled forward's backward graph runs here (AOTAutograd)
    assert x.grad is not None
    return out.detach(), x.grad


def check_compile(device: torch.device, quick: bool) -> dict[str, Any]:
    backend = "eager" if quick else "inductor"
    torch._dynamo.reset()
    rows = []
    for name, loss in _loss_fns(device).items():
        kind = "c51" if name == "c51" else "hl_gauss"
        logits, target = _case_inputs((64,), 51, kind, device, seed=3)
        row: dict[str, Any] = {"loss": name, "backend": backend}
        try:
            t0 = time.perf_counter()
            compiled = torch.compile(loss, fullgraph=True, backend=backend)
            out, grad = _loss_and_grad(compiled, logits, target)
            row["compile_s"] = round(time.perf_counter() - t0, 2)
            ref, ref_grad = _loss_and_grad(loss, logits, target)
            loss_err, grad_err = _errors(out, grad, ref.double(), ref_grad.double())
            row.update(loss_rel_err=loss_err, grad_rel_err=grad_err)
            row["passed"] = loss_err <= 1e-5 and grad_err <= 1e-5
        except Exception as exc:
            row.update(passed=False, error=f"{type(exc).__name__}: {str(exc)[:500]}")
        rows.append(row)
    value_fn = _loss_fns(device)["hl_gauss"]
    try:
        logits = _case_inputs((64,), 51, "hl_gauss", device, 4)[0]
        compiled_value = torch.compile(value_fn.value_from_logits, fullgraph=True, backend=backend)
        err = float((compiled_value(logits) - value_fn.value_from_logits(logits)).abs().max())
        rows.append({"loss": "value readout", "backend": backend, "passed": err <= 1e-5})
    except Exception as exc:
        rows.append({"loss": "value readout", "passed": False, "error": repr(exc)[:500]})
    return {"passed": all(r["passed"] for r in rows), "cases": rows}


def check_autocast(device: torch.device, quick: bool) -> dict[str, Any]:
    torch.manual_seed(0)
    rows = []
    head = torch.nn.Linear(16, 51).to(device)
    feats = torch.randn(128, 16, device=device)
    for name, loss in _loss_fns(device).items():
        kind = "c51" if name == "c51" else "hl_gauss"
        _, target = _case_inputs((128,), 51, kind, device, seed=5)
        with torch.autocast(device.type, dtype=torch.bfloat16):
            logits = head(feats)
            out = loss(logits, target)
        out.backward()
        grad = head.weight.grad
        ref = loss(logits.detach().float(), target)
        err = float((out.detach() - ref).abs() / ref.abs())
        ok = out.dtype == torch.float32 and logits.dtype == torch.bfloat16 and err <= 1e-6
        ok = ok and grad is not None and bool(torch.isfinite(grad).all())
        rows.append({"loss": name, "passed": ok, "rel_err": err, "logits": str(logits.dtype)})
        head.zero_grad(set_to_none=True)
    return {"passed": all(r["passed"] for r in rows), "cases": rows}


def _train_step(
    loss: Any, model: Any, opt: Any, x: Tensor, target: Tensor, c51_inputs: tuple[Tensor, ...]
) -> None:
    """One step as a training loop runs it: (C51: the projected target), loss, SGD, readout."""
    if isinstance(loss, C51Loss):
        next_q, rewards, dones = c51_inputs
        target = loss.project(next_q, rewards, 0.99, dones)
    out = loss(model(x), target)
    opt.zero_grad(set_to_none=True)
    out.backward()
    opt.step()
    with torch.no_grad():
        loss.value_from_logits(model(x))


def check_no_sync(device: torch.device, quick: bool) -> dict[str, Any]:
    if device.type != "cuda":
        return {"skipped": "CUDA only: torch.cuda.set_sync_debug_mode needs a CUDA device"}
    rows = []
    for name, loss in _loss_fns(device).items():
        torch.manual_seed(0)
        layers = [torch.nn.Linear(16, 64), torch.nn.ReLU(), torch.nn.Linear(64, 51)]
        model = torch.nn.Sequential(*layers).to(device)
        opt = torch.optim.SGD(model.parameters(), lr=1e-2)
        x = torch.randn(256, 16, device=device)
        kind = "c51" if name == "c51" else "hl_gauss"
        _, target = _case_inputs((256,), 51, kind, device, seed=6)
        c51_inputs = (
            torch.softmax(torch.randn(256, 51, device=device), -1),
            torch.randn(256, device=device),
            torch.zeros(256, device=device),
        )
        args = (loss, model, opt, x, target, c51_inputs)
        row: dict[str, Any] = {"loss": name}
        _train_step(*args)  # warm-up outside the check (lazy initialisation may sync once)
        torch.cuda.synchronize()
        try:
            torch.cuda.set_sync_debug_mode("error")
            for _ in range(3):
                _train_step(*args)
            row["passed"] = True
        except RuntimeError as exc:
            row.update(passed=False, error=str(exc)[:500], where=traceback.format_exc()[-1500:])
        finally:
            torch.cuda.set_sync_debug_mode("default")
        rows.append(row)
    return {"passed": all(r["passed"] for r in rows), "cases": rows}


# ------------------------------------------------------------------------------------------
# DQN training and timings
# ------------------------------------------------------------------------------------------


def check_dqn(device: torch.device, quick: bool) -> dict[str, Any]:
    try:
        from hlgauss_torch.sb3 import HLGaussDQN, cartpole_dqn_kwargs
    except ImportError as exc:
        return {"skipped": f"the sb3 extra is not installed ({exc})"}
    steps = 300 if quick else 5000
    kwargs = cartpole_dqn_kwargs()  # the shipped recipe, training more often on a short budget
    kwargs.update(learning_starts=1000, train_freq=64, gradient_steps=32)
    if quick:
        kwargs.update(learning_starts=100, train_freq=32, gradient_steps=4)
        kwargs["policy_kwargs"] = {"net_arch": [64, 64]}
    model = HLGaussDQN("MlpPolicy", "CartPole-v1", device=device, seed=0, **kwargs)
    t0 = time.perf_counter()
    model.learn(steps)
    seconds = time.perf_counter() - t0
    obs = torch.as_tensor(model.env.reset(), device=model.device)  # type: ignore[union-attr]
    with torch.no_grad():
        q = model.policy.q_net(obs.float())
    returns = [ep["r"] for ep in model.ep_info_buffer or ()]
    on_device = all(p.device.type == device.type for p in model.policy.parameters())
    return {
        "passed": bool(torch.isfinite(q).all()) and on_device and model.num_timesteps >= steps,
        "steps": model.num_timesteps,
        "gradient_steps": model._n_updates,
        "seconds": seconds,
        "env_steps_per_s": model.num_timesteps / seconds,
        "mean_return_last_episodes": sum(returns) / len(returns) if returns else None,
        "policy_device": str(next(model.policy.parameters()).device),
    }


def check_timing(device: torch.device, quick: bool) -> dict[str, Any]:
    shapes = [(32, 51)] if quick else [(32, 51), (4096, 101), (65536, 101), (1024, 18, 51)]
    rounds, block_s, warmup = (3, 0.005, 2) if quick else (15, 0.05, 10)
    rng = random.Random(0)
    out: dict[str, Any] = {"rounds": rounds, "block_s": block_s, "shapes": {}}
    for shape in shapes:
        inputs = loss_speed.make_inputs(shape, device, seed=0)
        per_shape: dict[str, Any] = {}
        for family, candidates in (
            ("hl_gauss", loss_speed.hl_candidates(shape, device)),
            ("two_hot", loss_speed.two_hot_candidates(shape, device)),
        ):
            steps = {n: loss_speed.make_step("loss", f, inputs) for n, f in candidates.items()}
            raw = loss_speed.run_suite(steps, rounds, block_s, 10_000, device, rng, warmup)
            summary = loss_speed.summarise(raw, loss_speed.REFERENCES[family])
            per_shape[family] = {
                n: {
                    "median_us": round(s["median_wall_us"], 2),
                    "ratio": {r: round(v["wall"], 3) for r, v in s["ratio"].items()},
                }
                for n, s in summary.items()
            }
        out["shapes"][str(shape)] = per_shape
    out["hl_gauss_pytorch"] = loss_speed.hl_gauss_pytorch is not None
    return {"passed": True, **out}


CHECKS: dict[str, Callable[[torch.device, bool], dict[str, Any]]] = {
    "accuracy": check_accuracy,
    "compile": check_compile,
    "autocast": check_autocast,
    "no_sync": check_no_sync,
    "dqn": check_dqn,
    "timing": check_timing,
}


# ------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------


def _status(res: dict[str, Any]) -> str:
    if "skipped" in res:
        return "skipped"
    return "pass" if res.get("passed") else "fail"


def markdown(res: dict[str, Any]) -> str:
    meta = res["meta"]
    lines = [
        "# Device check",
        "",
        f"Device: {meta['device']} ({meta.get('gpu') or meta.get('processor')}); torch "
        f"{meta['torch']}; native path: {meta['native_path']}; quick: {meta['quick']}; "
        f"{meta['seconds']:.0f} s.",
        "",
        "| check | status | details |",
        "| --- | --- | --- |",
    ]
    for name, r in res["checks"].items():
        if "skipped" in r:
            detail = r["skipped"]
        elif "cases" in r:
            bad = [c for c in r["cases"] if not c["passed"]]
            detail = f"{len(r['cases']) - len(bad)}/{len(r['cases'])} cases pass"
            if bad:
                detail += "; failing: " + ", ".join(
                    f"{c.get('backend', '')} {c.get('case') or c.get('loss')}".strip() for c in bad
                )
        elif name == "dqn":
            detail = (
                f"{r['steps']} steps, {r['gradient_steps']} gradient steps in {r['seconds']:.1f} s "
                f"on {r['policy_device']}; mean return {r['mean_return_last_episodes']}"
            )
        elif "error" in r:
            detail = r["error"].splitlines()[0][:200]
        else:
            detail = ""
        lines.append(f"| {name} | {_status(r)} | {detail} |")
    timing = res["checks"].get("timing", {})
    if "shapes" in timing:
        lines += [
            "",
            "## Loss timings (forward + backward, float32)",
            "",
            f"Median over {timing['rounds']} interleaved rounds of the per-round ratio "
            "(lower is faster).",
            "",
            "| shape | loss | ours (us) | ratio to reference |",
            "| --- | --- | --- | --- |",
        ]
        for shape, fams in timing["shapes"].items():
            for fam, cands in fams.items():
                ours = cands.get("ours", {})
                ratios = ", ".join(f"{k}: {v:.2f}x" for k, v in ours.get("ratio", {}).items())
                lines.append(f"| {shape} | {fam} | {ours.get('median_us', '')} | {ratios} |")
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny budgets (also HLGAUSS_QUICK=1)")
    p.add_argument("--device", default=None, help="cuda (default when available) or cpu")
    p.add_argument("--only", nargs="*", choices=list(CHECKS), help="run only these checks")
    p.add_argument("--out", type=Path, default=RESULTS, help="directory for the results")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    quick = quick_mode(args.quick)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    t0 = time.perf_counter()
    checks: dict[str, Any] = {}
    for name in args.only or list(CHECKS):
        start = time.perf_counter()
        print(f"== {name} ==", file=sys.stderr, flush=True)
        try:
            checks[name] = CHECKS[name](device, quick)
        except Exception as exc:  # a crash is a failed check, recorded, and the rest still run
            checks[name] = {"passed": False, "error": f"{exc!r}\n{traceback.format_exc()}"}
        checks[name]["seconds"] = round(time.perf_counter() - start, 2)
        print(f"   {_status(checks[name])} ({checks[name]['seconds']} s)", file=sys.stderr)
    meta = {
        **environment(),
        "device": str(device),
        "quick": quick,
        "native_path": native.info()["path"],
        "seconds": time.perf_counter() - t0,
    }
    if device.type == "cuda":
        meta["gpu"] = torch.cuda.get_device_name(device)
        meta["cuda"] = torch.version.cuda
    res = {"meta": meta, "checks": checks}
    stem = "device_check" if device.type == "cuda" and not quick else "device_check_quick"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{stem}.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
    (args.out / f"{stem}.md").write_text(markdown(res))
    print(markdown(res))
    return res


if __name__ == "__main__":
    result = main()
    sys.exit(0 if all(_status(r) != "fail" for r in result["checks"].values()) else 1)
