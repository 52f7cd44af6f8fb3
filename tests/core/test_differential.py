"""Differential harness: the losses and readouts against a float64 reference, in every mode.

Each case draws (from a fixed seed) a loss or readout, a backend (native kernels or pure
PyTorch, forced for the call), a dtype, a batch layout (contiguous, transposed, sliced,
expanded, ``(B, T, K)`` and its permutation), a size, a reduction, a weight and a mask (with
and without ``requires_grad``) and an autograd mode (``backward``, ``autograd.grad``,
``create_graph`` with a second derivative, ``no_grad``, ``inference_mode``,
``torch.func.grad`` / ``vmap`` / ``jacrev`` and a ``grad`` of ``grad``, ``torch.jit.trace``,
``torch.compile``). Value, gradient and second derivative, or the designed error, are
compared with a reference written here from the formulas (paper §3: the HL-Gauss bin masses,
the Two-Hot split, C51's projection, the cross-entropy), in float64 through plain autograd,
never through the library's code.

Sizes straddle every backend threshold in ``hlgauss_torch.THRESHOLDS`` for the losses
the threshold concerns; ``test_every_backend_threshold_is_crossed`` checks that. The default
budget is small; ``pytest --slow`` runs a larger one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import math
import random
import warnings
from collections.abc import Callable
from typing import Any

import pytest
import torch
from torch import Tensor

from hlgauss_torch import C51Loss, HLGaussLoss, TwoHotLoss, native
from hlgauss_torch import functional as F
from hlgauss_torch._backend import THRESHOLDS, force
from hlgauss_torch._validation import window_size
from hlgauss_torch.native import _abi, _threads

backend_module = importlib.import_module("hlgauss_torch._backend")

#: every size at which a call changes implementation or thread count: the backend's table,
#: the kernels' thread grains (a second OpenMP thread joins at twice the grain) and the
#: widest HL-Gauss window built inside a row
SIZES = {
    **THRESHOLDS,
    "OPENMP_GRAIN_LOGITS": 2 * _threads.OPENMP_GRAIN_LOGITS,
    "PTHREAD_MIN_LOGITS": _threads.PTHREAD_MIN_LOGITS,
    "MAX_ROW_WINDOW": _abi.MAX_ROW_WINDOW,
}

SEED = 20261217
LO, HI = -5.0, 5.0
LOSSES = ("hl_gauss", "two_hot", "c51", "probs")
READOUTS = ("value", "from_probs", "entropy")
LAYOUTS = ("contiguous", "transposed", "sliced", "expanded", "btk", "btk_permuted")
MODES = (
    "backward",
    "grad",
    "create_graph",
    "no_grad",
    "inference",
    "func_grad",
    "func_grad_grad",
    "vmap",
    "jacrev",
    "trace",
    "trace_no_grad",
    "compile",
)
NO_GRAPH_MODES = ("no_grad", "inference", "trace_no_grad")
SMALL_MODES = ("jacrev", "compile")  # cost grows with the size: small cases only
DTYPES = ("float32", "float64", "bfloat16")
TOL = {"float64": 1e-9, "float32": 3e-5, "bfloat16": 3e-2}

#: which (family, backend, HL-Gauss out_of_range, threads) each threshold changes the path of
THRESHOLD_USERS: dict[str, list[tuple[str, str, str, str]]] = {
    "DENSE_MAX_LOGITS": [
        ("hl_gauss", "torch", "clip", "openmp"),
        ("two_hot", "torch", "clip", "openmp"),
        ("hl_gauss", "native", "truncate", "openmp"),
    ],
    "NATIVE_MIN_LOGITS": [
        ("probs", "native", "clip", "openmp"),
        ("c51", "native", "clip", "openmp"),
        ("hl_gauss", "native", "truncate", "openmp"),
    ],
    "NATIVE_ROW_MAX_LOGITS": [("hl_gauss", "native", "clip", "openmp")],
    "NATIVE_EXPECTED_MIN_LOGITS": [("value", "native", "clip", "openmp")],
    "OPENMP_GRAIN_LOGITS": [
        ("two_hot", "native", "clip", "openmp"),
        ("hl_gauss", "native", "clip", "openmp"),
        ("probs", "native", "clip", "openmp"),
    ],
    "PTHREAD_MIN_LOGITS": [
        ("two_hot", "native", "clip", "pthreads"),
        ("hl_gauss", "native", "clip", "pthreads"),
    ],
    "MAX_ROW_WINDOW": [("hl_gauss", "native", "clip", "openmp")],
}


@dataclasses.dataclass(frozen=True)
class Case:
    family: str
    backend: str
    dtype: str
    layout: str
    rows: int
    bins: int
    reduction: str
    weight: str  # "none" | "plain" | "grad" (requires_grad)
    mask: bool
    mode: str
    validate: bool
    out_of_range: str
    sigma_ratio: float
    hostile: bool  # -inf logits in bins without target mass
    threads: str
    seed: int
    threshold: str = ""  # the threshold this case was drawn to straddle

    @property
    def logits(self) -> int:
        """Logits per call (per sample under vmap)."""
        return math.prod(_logical_shape(self))

    def __str__(self) -> str:
        w = {"none": "", "plain": "-w", "grad": "-wgrad"}[self.weight]
        return (
            f"{self.family}-{self.backend}-{self.dtype}-{self.layout}-{self.rows}x{self.bins}-"
            f"{self.reduction}{w}{'-mask' if self.mask else ''}-{self.mode}"
            f"{'-validate' if self.validate else ''}-{self.out_of_range}-s{self.sigma_ratio:g}"
            f"{'-inf' if self.hostile else ''}-{self.threads}-{self.seed}"
        )


def _window(case: Case) -> int:
    """The HL-Gauss row window of the case's module (0 for other families)."""
    if case.family != "hl_gauss":
        return 0
    module = _module(case)
    return window_size(module.sigma, module.support.min_width, module.num_bins)


def _module(case: Case) -> Any:
    k = case.bins
    if case.family in ("hl_gauss", *READOUTS):
        return HLGaussLoss(
            LO,
            HI,
            k,
            sigma_ratio=case.sigma_ratio,
            reduction=case.reduction,  # type: ignore[arg-type]
            out_of_range=case.out_of_range,  # type: ignore[arg-type]
            validate_args=case.validate,
        )
    if case.family == "two_hot":
        return TwoHotLoss(LO, HI, k, reduction=case.reduction, validate_args=case.validate)  # type: ignore[arg-type]
    return C51Loss(LO, HI, k, reduction=case.reduction)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# drawing cases
# --------------------------------------------------------------------------------------------


def _draw(
    rng: random.Random,
    family: str | None = None,
    backend: str | None = None,
    out_of_range: str | None = None,
    threads: str = "openmp",
    rows: int | None = None,
    bins: int | None = None,
    sigma_ratio: float | None = None,
    threshold: str = "",
) -> Case:
    family = family or rng.choice(LOSSES + READOUTS)
    large = rows is not None and rows * (bins or 51) > 4096
    modes = [m for m in MODES if not (large and m in SMALL_MODES)]
    if threshold == "NATIVE_EXPECTED_MIN_LOGITS":
        modes = list(NO_GRAPH_MODES)  # the native readout runs where no graph is built
    mode = rng.choice(modes)
    if mode == "compile" and rng.random() < 0.8:  # compiling is slow: keep few such cases
        mode = rng.choice([m for m in modes if m != "compile"])
    if bins is None:
        bins = rng.choice((2, 3, 11, 51, 101) if family not in ("hl_gauss",) else (11, 51, 101))
    if rows is None:
        rows = rng.choice((1, 2, 7, 32, 100))
    layout = rng.choice(LAYOUTS)
    if mode == "vmap" and layout == "expanded":
        layout = "contiguous"
    readout = family in READOUTS
    return Case(
        family=family,
        backend=backend or rng.choice(("native", "torch")),
        dtype="float32" if threshold == "MAX_ROW_WINDOW" else rng.choice(DTYPES),
        layout=layout,
        rows=rows,
        bins=bins,
        reduction="none" if readout else rng.choice(("mean", "sum", "none")),
        weight="none" if readout else rng.choice(("none", "plain", "grad")),
        mask=False if readout else rng.random() < 0.3,
        mode=mode,
        validate=rng.random() < 0.5,
        out_of_range=out_of_range or (rng.choice(("clip", "truncate"))),
        sigma_ratio=sigma_ratio if sigma_ratio is not None else rng.choice((0.5, 0.75, 2.0)),
        hostile=family in ("two_hot", "probs", *READOUTS)
        and layout != "expanded"
        and bins >= 6
        and rng.random() < 0.3,
        threads=threads,
        seed=rng.randrange(1 << 30),
        threshold=threshold,
    )


def _threshold_cases(rng: random.Random, repeats: int) -> list[Case]:
    cases = []
    for name, users in THRESHOLD_USERS.items():
        t = SIZES[name]
        for family, backend, out_of_range, threads in users:
            for _ in range(repeats):
                if name == "MAX_ROW_WINDOW":  # window 2 ceil(6 sigma / w) + 1: 255 and 257 bins
                    for ratio in (126.5 / 6, 127.5 / 6):
                        cases.append(
                            _draw(
                                rng,
                                family,
                                backend,
                                out_of_range,
                                threads,
                                rows=8,
                                bins=301,
                                sigma_ratio=ratio,
                                threshold=name,
                            )
                        )
                    continue
                bins = 51
                for rows in ((t - 1) // bins, t // bins + 1):
                    cases.append(
                        _draw(
                            rng,
                            family,
                            backend,
                            out_of_range,
                            threads,
                            rows=rows,
                            bins=bins,
                            threshold=name,
                        )
                    )
    return cases


#: the loss families checked at every size of :data:`GRID_ROWS` in every autograd mode
GRID_FAMILIES = ("hl_gauss", "two_hot", "c51")
#: rows of 51 logits on both sides of NATIVE_MIN_LOGITS and DENSE_MAX_LOGITS
GRID_ROWS = (
    8,
    (THRESHOLDS["NATIVE_MIN_LOGITS"] - 1) // 51,
    THRESHOLDS["NATIVE_MIN_LOGITS"] // 51 + 1,
    THRESHOLDS["DENSE_MAX_LOGITS"] // 51,
    THRESHOLDS["DENSE_MAX_LOGITS"] // 51 + 1,
)
#: HL-Gauss's native window-edges path
GRID_ROWS_HL_GAUSS = (*GRID_ROWS, THRESHOLDS["NATIVE_ROW_MAX_LOGITS"] // 51 + 1)
GRID_MODES = ("create_graph", "func_grad", "vmap", "jacrev")


def _grid_cases(rng: random.Random) -> list[Case]:
    """Every family of :data:`GRID_FAMILIES` on both backends at every size of
    :data:`GRID_ROWS`: value, gradient, a weight's gradient and second derivatives of
    column-major logits under a mask (``create_graph``), and ``torch.func.grad``, ``vmap`` and
    ``jacrev`` of the mean loss."""
    cases = []
    for family in GRID_FAMILIES:
        rows_list = GRID_ROWS_HL_GAUSS if family == "hl_gauss" else GRID_ROWS
        for backend in ("native", "torch"):
            for i, rows in enumerate(rows_list):
                for mode in GRID_MODES:
                    case = _draw(rng, family, backend, "clip", rows=rows, bins=51)
                    second = mode == "create_graph"
                    cases.append(
                        dataclasses.replace(
                            case,
                            mode=mode,
                            dtype="float32",
                            layout="transposed" if second else "contiguous",
                            reduction=("mean", "sum")[i % 2] if second else "mean",
                            weight="grad" if second else "none",
                            mask=second,
                            validate=False,
                            hostile=False,
                        )
                    )
    return cases


def _cases(budget: str) -> list[Case]:
    rng = random.Random(SEED)
    repeats, random_cases = (1, 48) if budget == "default" else (4, 400)
    cases = _threshold_cases(rng, repeats)
    if budget == "default":
        cases += _grid_cases(random.Random(SEED + 2))
    cases += [_draw(rng) for _ in range(random_cases)]
    cases.append(_draw(random.Random(SEED + 1), "hl_gauss", rows=4, bins=11))
    cases[-1] = dataclasses.replace(cases[-1], mode="compile", layout="btk")
    return cases


DEFAULT_CASES = _cases("default")
SLOW_CASES = [c for c in _cases("slow") if c not in DEFAULT_CASES]


# --------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------


def _logical_shape(case: Case) -> tuple[int, ...]:
    """``(N, K)``, or ``(B, T, K)`` with ``B T = N`` for the ``(B, T, K)`` layouts."""
    if case.layout in ("btk", "btk_permuted"):
        b = 2 if case.rows % 2 == 0 else 1
        return (b, case.rows // b, case.bins)
    return (case.rows, case.bins)


def _to_base(values: Tensor, layout: str) -> Tensor:
    """A tensor whose :func:`_view` is ``values``, in the memory layout ``layout``."""
    if layout == "transposed":
        return values.transpose(-1, -2).contiguous()
    if layout == "sliced":
        base = torch.zeros((*values.shape[:-1], values.shape[-1] + 3), dtype=values.dtype)
        base[..., 1:-2] = values
        return base
    if layout == "expanded":
        return values[..., :1, :].clone()
    if layout == "btk_permuted":
        return values.transpose(-3, -2).contiguous()
    return values.clone()


def _view(base: Tensor, layout: str, shape: tuple[int, ...]) -> Tensor:
    if layout == "transposed":
        return base.transpose(-1, -2)
    if layout == "sliced":
        return base[..., 1:-2]
    if layout == "expanded":
        return base.expand(*base.shape[:-2], shape[-2], shape[-1])
    if layout == "btk_permuted":
        return base.transpose(-3, -2)
    return base


@dataclasses.dataclass
class Inputs:
    shape: tuple[int, ...]
    base: Tensor  # float64 values of the library's base (already rounded to its dtype)
    target: Tensor | None  # scalar targets (HL-Gauss, Two-Hot), float32
    probs64: Tensor | None  # the reference target probabilities
    probs: Tensor | None  # the library's given target probabilities (C51, probs), float32
    weight: Tensor | None
    mask: Tensor | None
    cotangent: Tensor  # for outputs with a batch shape
    direction: Tensor  # of the second derivative, like base


def _inputs(case: Case, module: Any, samples: int = 0) -> Inputs:
    """The case's inputs; ``samples > 0`` stacks that many independent samples (vmap)."""
    g = torch.Generator().manual_seed(case.seed)
    shape = _logical_shape(case)
    lead = (samples,) if samples else ()
    batch = (*lead, *shape[:-1])
    k = case.bins
    values = 3.0 * torch.randn((*lead, *shape), generator=g, dtype=torch.float64)
    if case.layout == "expanded":
        values = values[..., :1, :].expand_as(values)
    target = probs64 = probs = None
    if case.family in ("hl_gauss", "two_hot"):
        span = HI - LO
        pad = 3 * case.sigma_ratio * span / k if case.out_of_range == "truncate" else span
        t = (LO - pad) + (span + 2 * pad) * torch.rand(batch, generator=g, dtype=torch.float64)
        atoms = _ref_atoms(module)
        on_atom = torch.rand(batch, generator=g) < 0.2  # exactly on atoms and at the ends
        t = torch.where(on_atom, atoms[torch.randint(0, atoms.numel(), batch, generator=g)], t)
        target = t.float()
        if case.family == "hl_gauss":
            probs64 = _ref_hl_gauss(target.double(), module, case.out_of_range)
        else:
            probs64 = _ref_two_hot(target.double(), atoms)
    given = torch.float64 if case.dtype == "float64" else torch.float32  # target probabilities
    if case.family == "c51":
        q = torch.softmax(2 * torch.randn((*lead, *shape), generator=g), -1).to(given)
        r = 4.0 * torch.randn(batch, generator=g, dtype=given)
        gamma = torch.rand(batch, generator=g, dtype=given) if case.seed % 2 else 0.99
        dones = torch.rand(batch, generator=g) < 0.2
        with _backend(case):
            probs = module.project(q, r, gamma, dones)
        z = module.centers.double()
        gamma64 = gamma.double() if isinstance(gamma, Tensor) else gamma
        probs64 = _ref_c51_projection(q.double(), r.double(), gamma64, dones, z)
        _close(probs, probs64, TOL[str(given).split(".")[1]], "C51 projection")
    elif case.family == "probs":
        raw = torch.rand((*lead, *shape), generator=g, dtype=torch.float64)
        raw = torch.where(torch.rand(raw.shape, generator=g) < 0.3, 0.0, raw)
        raw[..., 0] += 1e-3  # every row has mass
        probs64 = (raw / raw.sum(-1, keepdim=True)).to(given).double()
        probs = probs64.to(given)
        if case.layout in ("transposed", "btk_permuted"):  # the target in the same layout
            probs = _view(_to_base(probs, case.layout), case.layout, shape)
    if case.hostile:
        if probs64 is not None:
            free = probs64 == 0
            free = free & free.roll(1, -1) & free.roll(-1, -1)  # a bin away from any mass
        else:
            free = torch.rand(values.shape, generator=g) < 0.3
            free[..., 0] = False
        values = values.masked_fill(free, -math.inf)
    weight = mask = None
    if case.weight != "none":
        weight = 2 * torch.rand(shape[:-1], generator=g)
    if case.mask:
        mask = torch.rand(shape[:-1], generator=g) < 0.7
    dtype = getattr(torch, case.dtype)
    base = _to_base(values, case.layout).to(dtype).double()
    out_shape = batch if case.reduction == "none" else lead
    return Inputs(
        shape=shape,
        base=base,
        target=target,
        probs64=probs64,
        probs=probs,
        weight=weight,
        mask=mask,
        cotangent=torch.randn(out_shape, generator=g, dtype=torch.float64),
        direction=torch.randn(base.shape, generator=g, dtype=torch.float64),
    )


# --------------------------------------------------------------------------------------------
# the float64 reference (paper §3), independent of the library
# --------------------------------------------------------------------------------------------


def _ref_atoms(module: Any) -> Tensor:
    """Bin centres (HL-Gauss) or atoms (Two-Hot, C51) from the module's support."""
    return module.centers.double()


def _ref_hl_gauss(y: Tensor, module: Any, out_of_range: str) -> Tensor:
    """``p_i = Phi((e_{i+1} - y) / sigma) - Phi((e_i - y) / sigma)``, renormalised."""
    e = module.edges.double()
    if out_of_range == "clip":
        y = y.clamp(e[0], e[-1])
    cdf = torch.special.ndtr((e - y.unsqueeze(-1)) / module.sigma)
    mass = cdf[..., 1:] - cdf[..., :-1]
    return mass / mass.sum(-1, keepdim=True)


def _ref_two_hot(y: Tensor, z: Tensor) -> Tensor:
    """For ``z_i <= y <= z_{i+1}``: ``p_i = (z_{i+1} - y) / (z_{i+1} - z_i)``, and ``p_{i+1}``."""
    k = z.numel()
    y = y.clamp(z[0], z[-1])
    i = (y.unsqueeze(-1) >= z[1:-1]).sum(-1)  # interior atoms at or below y: the lower atom
    lo, hi = z[i], z[(i + 1).clamp_max(k - 1)]
    frac = (y - lo) / (hi - lo)
    p = torch.zeros((*y.shape, k), dtype=torch.float64)
    p.scatter_(-1, i.unsqueeze(-1), (1 - frac).unsqueeze(-1))
    return p.scatter_add(-1, (i + 1).unsqueeze(-1), frac.unsqueeze(-1))


def _ref_c51_projection(q: Tensor, r: Tensor, gamma: Any, dones: Tensor, z: Tensor) -> Tensor:
    """Bellemare et al. 2017, eq. 7: each ``q_j`` moves to ``Tz_j = r + gamma (1 - d) z_j``
    (clamped to the support) and is split between the two atoms around it by linear
    interpolation (on the support's atoms as stored, which float32 leaves not quite uniform).
    """
    k = z.numel()
    gamma = gamma.unsqueeze(-1) if isinstance(gamma, Tensor) else gamma
    not_done = (~dones).double().unsqueeze(-1)
    tz = (r.unsqueeze(-1) + gamma * not_done * z).clamp(z[0], z[-1])
    i = (tz.unsqueeze(-1) >= z[1:-1]).sum(-1)  # the atom at or below Tz_j, in [0, K - 2]
    lo, hi = z[i], z[(i + 1).clamp_max(k - 1)]
    frac = ((tz - lo) / (hi - lo)).clamp(0, 1)
    out = torch.zeros_like(q)
    out.scatter_add_(-1, i, q * (1 - frac))
    return out.scatter_add(-1, (i + 1).clamp_max(k - 1), q * frac)


def _ref_cross_entropy(logits: Tensor, p: Tensor) -> Tensor:
    """``-sum_i p_i log_softmax(l)_i``, a bin without mass adding 0."""
    logp = torch.log_softmax(logits, -1)
    return -(torch.where(p > 0, logp, 0.0) * p).sum(-1)


def _ref_reduce(ce: Tensor, case: Case, weight: Tensor | None, mask: Tensor | None) -> Tensor:
    if weight is not None:
        ce = ce * weight
    if mask is not None:
        ce = torch.where(mask, ce, 0.0)
    if case.reduction == "none":
        return ce
    total = ce.sum()
    if case.reduction == "sum":
        return total
    count = mask.sum() if mask is not None else math.prod(_logical_shape(case)[:-1])
    return total / max(int(count), 1)


def _ref_forward(case: Case, inp: Inputs, module: Any, view: Tensor, weight: Any) -> Tensor:
    if case.family in LOSSES:
        assert inp.probs64 is not None
        return _ref_reduce(_ref_cross_entropy(view, inp.probs64), case, weight, inp.mask)
    s = torch.softmax(view, -1)
    if case.family in ("value", "from_probs"):
        return s @ module.centers.double()
    return -(s * torch.where(s > 0, torch.log_softmax(view, -1), 0.0)).sum(-1)


# --------------------------------------------------------------------------------------------
# running a case
# --------------------------------------------------------------------------------------------


def _backend(case: Case) -> contextlib.AbstractContextManager[None]:
    """The case's backend, and its thread mode where it differs from this process's."""
    on = case.backend == "native"
    threads = case.threads if on and case.threads != native.info()["threads"] else None
    return force(native=on, threads=threads)


def _library_forward(case: Case, module: Any, inp: Inputs) -> Callable[..., Tensor]:
    """``f(logits view, weight, target, probs) -> output`` through the public API."""
    kwargs: dict[str, Any] = {"mask": inp.mask}

    def f(view: Tensor, weight: Tensor | None, target: Any, probs: Any) -> Tensor:
        if case.family in ("hl_gauss", "two_hot"):
            return module(view, target, weight=weight, **kwargs)  # type: ignore[no-any-return]
        if case.family == "c51":
            return module(view, probs, weight=weight, **kwargs)  # type: ignore[no-any-return]
        if case.family == "probs":
            return F.cross_entropy_with_probs(
                view,
                probs,
                reduction=case.reduction,  # type: ignore[arg-type]
                weight=weight,
                **kwargs,
            )
        if case.family == "value":
            return module.value_from_logits(view)  # type: ignore[no-any-return]
        if case.family == "from_probs":
            return module.transform_from_probs(torch.softmax(view, -1))  # type: ignore[no-any-return]
        return F.categorical_entropy(view)

    return f


def _scalar(out: Tensor, cotangent: Tensor) -> Tensor:
    return (out * cotangent.to(out.dtype)).sum()


def _results(case: Case, module: Any, inp: Inputs, lib: bool) -> dict[str, Tensor]:
    """Output, gradients and second derivatives in the case's mode (library or reference)."""
    dtype = getattr(torch, case.dtype) if lib else torch.float64
    base = inp.base.to(dtype, copy=True).requires_grad_(case.mode not in NO_GRAPH_MODES)
    weight = inp.weight
    if weight is not None:
        weight = weight.to(torch.float32 if lib else torch.float64, copy=True)
        weight.requires_grad_(case.weight == "grad" and case.mode not in NO_GRAPH_MODES)
    target, probs = inp.target, inp.probs
    if lib:
        forward = _library_forward(case, module, inp)
    else:

        def forward(view: Tensor, weight: Any, target: Any, probs: Any) -> Tensor:
            return _ref_forward(case, inp, module, view, weight)

    def f(b: Tensor, w: Any = weight) -> Tensor:
        return forward(_view(b, case.layout, inp.shape), w, target, probs)

    wrt = [base] + ([weight] if weight is not None and weight.requires_grad else [])
    mode = case.mode if lib else _reference_mode(case.mode)
    u, v = inp.cotangent, inp.direction.to(dtype)
    if mode in ("backward", "grad", "create_graph", "trace"):
        return _autograd_results(mode, f, wrt, u, v)
    return _other_results(mode, f, base, u, v)


def _autograd_results(
    mode: str, f: Callable[..., Tensor], wrt: list[Tensor], u: Tensor, v: Tensor
) -> dict[str, Tensor]:
    """Modes through ``torch.autograd``: gradients for the logits (and a weight needing one)."""
    if mode == "trace":
        out = _traced(f, tuple(wrt))(*wrt)
    else:
        out = f(*wrt)
    scalar = _scalar(out, u)
    grads: tuple[Any, ...]
    if mode == "backward":
        scalar.backward()
        grads = tuple(x.grad for x in wrt)
    else:
        grads = torch.autograd.grad(scalar, wrt, create_graph=mode == "create_graph")
    res = {"value": out, "grad": grads[0], **({"wgrad": grads[1]} if len(wrt) > 1 else {})}
    if mode == "create_graph":
        second = torch.autograd.grad((grads[0] * v).sum(), wrt, allow_unused=True)
        res["hvp"] = _zero_if_none(second[0], wrt[0])
        if len(wrt) > 1:
            res["whvp"] = _zero_if_none(second[1], wrt[1])
    return res


def _other_results(
    mode: str, f: Callable[..., Tensor], base: Tensor, u: Tensor, v: Tensor
) -> dict[str, Tensor]:
    """No-graph modes, ``torch.func`` transforms and ``torch.compile`` (logits only)."""
    if mode == "trace_no_grad":
        with torch.no_grad():
            return {"value": _traced(f, (base,))(base)}
    if mode in NO_GRAPH_MODES:
        with torch.no_grad() if mode == "no_grad" else torch.inference_mode():
            out = f(base)
        assert not out.requires_grad
        return {"value": out}
    if mode == "compile":
        torch._dynamo.reset()
        out = torch.compile(f, fullgraph=True)(base)
        return {"value": out, "grad": torch.autograd.grad(_scalar(out, u), base)[0]}
    out, b = f(base), base.detach()
    if mode == "func_grad":
        return {"value": out, "grad": torch.func.grad(lambda c: _scalar(f(c), u))(b)}
    if mode == "func_grad_grad":

        def first(x: Tensor) -> Tensor:
            return (torch.func.grad(lambda c: _scalar(f(c), u))(x) * v).sum()

        return {"value": out, "hvp": torch.func.grad(first)(b)}
    assert mode == "jacrev", mode
    jac = torch.func.jacrev(f)(b)
    return {"value": out, "grad": torch.tensordot(u.to(jac.dtype), jac, dims=u.ndim)}


def _traced(f: Callable[..., Tensor], inputs: tuple[Tensor, ...]) -> Callable[..., Tensor]:
    """``f`` traced on other values of the same shapes (a trace must not keep its outputs)."""
    g = torch.Generator().manual_seed(1)
    example = tuple(
        torch.where(torch.isfinite(x), torch.randn(x.shape, generator=g, dtype=x.dtype), x)
        .detach()
        .requires_grad_(x.requires_grad)
        for x in inputs
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings about shapes taken as constants
        return torch.jit.trace(lambda *a: f(*a), example, check_trace=False)  # type: ignore[no-any-return]


def _reference_mode(mode: str) -> str:
    """The reference's plain-autograd mode with the same results as ``mode``."""
    return {
        "func_grad": "grad",
        "jacrev": "grad",
        "trace": "grad",
        "compile": "grad",
        "func_grad_grad": "create_graph",
        "inference": "no_grad",
        "trace_no_grad": "no_grad",
    }.get(mode, mode)


def _zero_if_none(g: Tensor | None, like: Tensor) -> Tensor:
    return torch.zeros_like(like) if g is None else g


def _vmap_results(case: Case, module: Any, inp: Inputs, lib: bool) -> dict[str, Tensor]:
    """Per-sample outputs of ``vmap`` over stacked samples, and the gradient through it."""
    dtype = getattr(torch, case.dtype) if lib else torch.float64
    base = inp.base.to(dtype, copy=True).requires_grad_(True)
    weight = None if inp.weight is None else inp.weight.to(torch.float32 if lib else dtype)
    if lib:
        forward = _library_forward(case, module, inp)

        def one(b: Tensor, t: Any, p: Any) -> Tensor:
            return forward(_view(b, case.layout, inp.shape), weight, t, p)

        target, probs = inp.target, inp.probs
        dims = (0, 0 if target is not None else None, 0 if probs is not None else None)
        out = torch.func.vmap(one, in_dims=dims)(base, target, probs)
    else:  # the reference loops over the samples
        outs = []
        for i in range(base.shape[0]):
            p64 = None if inp.probs64 is None else inp.probs64[i]
            sample = dataclasses.replace(inp, probs64=p64)
            view = _view(base[i], case.layout, inp.shape)
            outs.append(_ref_forward(case, sample, module, view, weight))
        out = torch.stack(outs)
    (grad,) = torch.autograd.grad(_scalar(out, inp.cotangent), base)
    return {"value": out, "grad": grad}


def _designed_error(case: Case) -> str | None:
    """The error a case must raise, if any (a match for ``pytest.raises``)."""
    if case.mode == "vmap" and case.validate and case.family in ("hl_gauss", "two_hot"):
        return "validate_args=False"  # the NaN check cannot branch on batched data
    return None


def _close(actual: Tensor, expected: Tensor, rtol: float, what: str, floor: float = 1e-12) -> None:
    a, e = actual.detach().double(), expected.detach().double()
    assert a.shape == e.shape, (what, a.shape, e.shape)
    finite = torch.isfinite(e)
    assert torch.equal(torch.isfinite(a), finite), f"{what}: non-finite entries differ"
    assert torch.equal(a[~finite], e[~finite]), f"{what}: infinite entries differ"
    if finite.any():
        scale = max(float(e[finite].abs().max()), floor)
        err = float((a[finite] - e[finite]).abs().max())
        assert err <= rtol * scale, f"{what}: max error {err:.3g} > {rtol:g} x {scale:.3g}"


def _run(case: Case) -> None:
    if case.backend == "native" and not native.available():
        pytest.skip(f"native kernels not loaded: {native.info()['reason']}")
    if case.threads == "pthreads" and case.backend == "native" and native.info()["threads"] is None:
        pytest.skip("no thread mode to switch")
    torch.manual_seed(case.seed)
    module = _module(case)
    samples = 2 if case.mode == "vmap" else 0
    inp = _inputs(case, module, samples)
    run = _vmap_results if samples else _results
    expected = run(case, module, inp, False)
    error = _designed_error(case)
    with _backend(case):
        if error is not None:
            with pytest.raises(RuntimeError, match=error):
                run(case, module, inp, True)
            return
        actual = run(case, module, inp, True)
    assert "value" in actual and set(actual) <= set(expected), (sorted(actual), sorted(expected))
    if case.family in LOSSES and case.dtype != "float64":
        assert actual["value"].dtype == torch.float32  # computed in at least float32
    for key, value in actual.items():
        ref = expected[key]
        # the gradients come back in the logits' dtype; the values are computed in >= float32
        low = case.dtype == "bfloat16" and (key != "value" or case.family == "from_probs")
        tol = TOL["bfloat16"] if low else TOL["float64" if case.dtype == "float64" else "float32"]
        if key in ("wgrad", "whvp"):  # weights are given in float32
            tol = max(tol, TOL["float32"])
        if key in ("hvp", "whvp") and case.dtype != "float64":
            tol *= 10  # a difference of float32 gradients
        # a readout's terms are probabilities times centres of up to max(|LO|, |HI|)
        floor = max(abs(LO), HI) if key == "value" and case.family in ("value", "from_probs") else 0
        _close(value, ref, tol, f"{case} {key}", max(floor, 1e-12))


@pytest.mark.parametrize("case", DEFAULT_CASES, ids=str)
def test_matches_the_float64_reference(case: Case) -> None:
    _run(case)


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "slow_case" in metafunc.fixturenames:  # the large budget only with --slow
        cases = SLOW_CASES if metafunc.config.getoption("--slow") else []
        metafunc.parametrize("slow_case", cases, ids=str)


@pytest.mark.slow
def test_matches_the_float64_reference_at_the_large_budget(slow_case: Case) -> None:
    _run(slow_case)


def test_every_backend_threshold_is_crossed() -> None:
    table = SIZES
    constants = {
        name
        for module in (F, native, backend_module, _threads, _abi)
        for name, value in vars(module).items()
        if name.isupper() and isinstance(value, int) and name.endswith(("_LOGITS", "_WINDOW"))
    }
    assert constants <= set(table), f"not in the threshold table: {constants - set(table)}"
    assert set(THRESHOLD_USERS) == set(table), "every threshold needs the losses it concerns"
    for name, users in THRESHOLD_USERS.items():
        t = table[name]
        for family, backend, out_of_range, threads in users:
            sizes = [
                _window(c) if name == "MAX_ROW_WINDOW" else c.logits
                for c in DEFAULT_CASES
                if (c.family, c.backend, c.out_of_range, c.threads)
                == (family, backend, out_of_range, threads)
            ]
            assert any(s < t for s in sizes) and any(s > t for s in sizes), (name, family)


def test_every_mode_layout_and_dtype_is_drawn() -> None:
    assert {c.mode for c in DEFAULT_CASES} == set(MODES)
    assert {c.layout for c in DEFAULT_CASES} == set(LAYOUTS)
    assert {c.dtype for c in DEFAULT_CASES} == set(DTYPES)
    assert {c.family for c in DEFAULT_CASES} == set(LOSSES + READOUTS)
    assert {c.weight for c in DEFAULT_CASES} == {"none", "plain", "grad"}


def test_every_loss_is_checked_at_every_size_in_every_autograd_mode() -> None:
    for family in GRID_FAMILIES:
        rows_list = GRID_ROWS_HL_GAUSS if family == "hl_gauss" else GRID_ROWS
        for backend in ("native", "torch"):
            for rows in rows_list:
                drawn = {
                    (c.mode, c.layout, c.weight, c.mask)
                    for c in DEFAULT_CASES
                    if (c.family, c.backend, c.rows, c.bins, c.validate)
                    == (family, backend, rows, 51, False)
                }
                assert ("create_graph", "transposed", "grad", True) in drawn, (family, rows)
                for mode in ("func_grad", "vmap", "jacrev"):
                    assert any(d[0] == mode for d in drawn), (family, backend, rows, mode)
