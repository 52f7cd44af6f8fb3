"""Independent references for the tests, written from the maths and computed in float64 or
arbitrary precision (mpmath). Nothing here imports hlgauss_torch."""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

import mpmath
import numpy as np

_DPS = 40


def _upper_tail(x: mpmath.mpf) -> mpmath.mpf:
    """P(Z > x) for a standard normal Z, without cancellation."""
    return mpmath.erfc(x / mpmath.sqrt(2)) / 2


def _normal_mass(a: mpmath.mpf, b: mpmath.mpf) -> mpmath.mpf:
    """P(a < Z < b), integrated from the side away from the mean."""
    if a >= 0:
        return _upper_tail(a) - _upper_tail(b)
    if b <= 0:
        return _upper_tail(-b) - _upper_tail(-a)
    return 1 - _upper_tail(-a) - _upper_tail(b)


def hl_gauss_ref(
    y: float, edges: Sequence[float], sigma: float, out_of_range: str = "clip"
) -> np.ndarray:
    """HL-Gauss probabilities p_i = Phi((e_{i+1} - y)/s) - Phi((e_i - y)/s), renormalised.

    ``clip``: y is first clipped into [e_0, e_K]. ``truncate``: the Gaussian at y itself is
    renormalised over the support (the paper's listing, computed exactly); for an infinite y
    that is the limit, a point mass on the end bin.
    """
    e = [float(v) for v in edges]
    k = len(e) - 1
    if math.isnan(y):
        raise ValueError("NaN target")
    if out_of_range == "clip":
        y = min(max(y, e[0]), e[-1])
    elif math.isinf(y):
        out = np.zeros(k)
        out[-1 if y > 0 else 0] = 1.0
        return out
    with mpmath.workdps(_DPS):
        ym, s = mpmath.mpf(y), mpmath.mpf(sigma)
        x = [(mpmath.mpf(v) - ym) / s for v in e]
        masses = [_normal_mass(x[i], x[i + 1]) for i in range(k)]
        total = mpmath.fsum(masses)
        return np.array([float(m / total) for m in masses], dtype=np.float64)


def two_hot_ref(y: float, atoms: Sequence[float]) -> np.ndarray:
    """Two-Hot: for z_i <= y <= z_{i+1}, p_i = (z_{i+1} - y)/dz, p_{i+1} = (y - z_i)/dz."""
    z = [float(v) for v in atoms]
    k = len(z)
    y = min(max(float(y), z[0]), z[-1])
    out = np.zeros(k)
    for i in range(k - 1):
        if z[i] <= y <= z[i + 1]:
            dz = z[i + 1] - z[i]
            out[i] = (z[i + 1] - y) / dz
            out[i + 1] = (y - z[i]) / dz
            return out
    raise AssertionError("unreachable")


def c51_textbook_ref(
    q: Sequence[float], r: float, gamma: float, done: float, vmin: float, vmax: float
) -> np.ndarray:
    """Bellemare et al. 2017, Algorithm 1: the per-atom loop with the floor == ceil case.

    Uniform atoms vmin + j dz; exact only where float64 represents them exactly (use dyadic
    supports with this one).
    """
    k = len(q)
    dz = (vmax - vmin) / (k - 1)
    m = np.zeros(k)
    for j in range(k):
        zj = vmin + j * dz
        tz = min(max(r + gamma * (1.0 - done) * zj, vmin), vmax)
        b = (tz - vmin) / dz
        lo, hi = math.floor(b), math.ceil(b)
        if lo == hi:
            m[lo] += q[j]
        else:
            m[lo] += q[j] * (hi - b)
            m[hi] += q[j] * (b - lo)
    return m


def c51_bracket_ref(
    q: Sequence[float], r: float, gamma: float, done: float, atoms: Sequence[float]
) -> np.ndarray:
    """The same loop on arbitrary increasing atoms: find the bracket of Tz by bisection."""
    z = [float(v) for v in atoms]
    k = len(z)
    m = np.zeros(k)
    for j in range(k):
        tz = min(max(r + gamma * (1.0 - done) * z[j], z[0]), z[-1])
        i = bisect.bisect_left(z, tz)
        if i < k and z[i] == tz:  # lands exactly on an atom (includes both clamped ends)
            m[i] += q[j]
            continue
        lo, hi = i - 1, i
        frac = (tz - z[lo]) / (z[hi] - z[lo])
        m[lo] += q[j] * (1.0 - frac)
        m[hi] += q[j] * frac
    return m


def log_softmax_ref(logits: np.ndarray) -> np.ndarray:
    l64 = np.asarray(logits, dtype=np.float64)
    mx = l64.max(-1, keepdims=True)
    return l64 - mx - np.log(np.exp(l64 - mx).sum(-1, keepdims=True))


def cross_entropy_ref(logits: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """-sum_i p_i log softmax(l)_i over the last axis, float64."""
    return -(np.asarray(probs, dtype=np.float64) * log_softmax_ref(logits)).sum(-1)


def softmax_ref(logits: np.ndarray) -> np.ndarray:
    return np.exp(log_softmax_ref(logits))
