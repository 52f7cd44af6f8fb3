"""Bin geometry: uniform and custom supports, and helpers to choose a range.

The support is the range ``[min_value, max_value]`` a categorical prediction covers. Its bins
appear in the paper (Farebrother et al. 2024, §3) in two forms, named the same way on every
loss, head and projection:

* **edges** ``e_0 < ... < e_K`` of K histogram bins (HL-Gauss, §3.1), whose **centers**
  ``(e_i + e_{i+1}) / 2`` are used for the readout;
* **centers** ``z_0 < ... < z_{K-1}`` alone, the atoms of Two-Hot (§3.1) and C51 (§3.2),
  where the readout is ``sum_i p_i z_i`` (:func:`uniform_centers` builds uniform ones).

:class:`Support` holds one support, built and validated once: the losses, the projection and
:class:`~hlgauss_torch.CategoricalHead` own one each (``module.support``) and keep its tensors
as buffers. All tensors here are 1-D.
"""

from __future__ import annotations

import contextlib
import math
import numbers
from collections.abc import Sequence
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor

from .transforms import ValueTransform

__all__ = [
    "SIGMA_MIN_RATIO",
    "Support",
    "bin_centers",
    "check_integer",
    "check_range",
    "check_real",
    "check_sigma",
    "padded_range",
    "return_range",
    "transformed_edges",
    "uniform_centers",
    "uniform_edges",
    "validate_support",
]


def check_integer(name: str, value: Any) -> None:
    """Raises ``TypeError`` unless ``value`` is an integer (Python or NumPy), not a bool.

    Examples:
        >>> import numpy as np
        >>> check_integer("num_bins", np.int64(51))
        >>> check_integer("num_bins", 51.0)
        Traceback (most recent call last):
        ...
        TypeError: num_bins must be an integer, got float
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")


def check_real(name: str, value: Any) -> None:
    """Raises ``TypeError`` unless ``value`` is a real number (Python or NumPy), not a bool.

    Examples:
        >>> import numpy as np
        >>> check_real("min_value", np.float32(0.5))
        >>> check_real("min_value", True)
        Traceback (most recent call last):
        ...
        TypeError: min_value must be a real number, got bool
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")


#: The narrowest HL-Gauss Gaussian accepted, as a fraction of the smallest bin width.
SIGMA_MIN_RATIO = 1e-6
# The smallest normal float32: ``1 / sigma`` must stay finite in the float32 kernels.
_SIGMA_MIN_ABS = 2.0**-126


def check_sigma(sigma: Any, min_width: float, name: str = "sigma", scale: float = 1.0) -> None:
    """Raises unless ``sigma`` is a finite number wide enough for bins ``min_width`` wide.

    A Gaussian narrower than :data:`SIGMA_MIN_RATIO` of the smallest bin is a one-hot target
    in all but name, and far narrower ones overflow float32 (``1 / sigma``, or the truncated
    form's log-masses) into NaN losses. ``name`` and ``scale`` say which argument the caller
    validates: ``sigma`` itself, or ``sigma_ratio`` with ``sigma = sigma_ratio * scale``.

    Examples:
        >>> check_sigma(0.3, min_width=0.4)
        >>> check_sigma(1e-45, min_width=0.4)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: sigma=1e-45 is too small for bins 0.4 wide: ... sigma >= 4e-07 (value units)...
    """
    check_real(name, sigma)
    value = float(sigma)
    if not (math.isfinite(value) and value > 0):
        unit = "" if name != "sigma" else " (value units)"
        raise ValueError(f"{name} must be a finite number > 0{unit}, got {sigma}")
    bound = max(SIGMA_MIN_RATIO * min_width, _SIGMA_MIN_ABS) / scale
    if value < bound:
        unit = "(value units)" if name == "sigma" else "(bin widths)"
        raise ValueError(
            f"{name}={sigma:g} is too small for bins {min_width:g} wide: it must be at least "
            f"{SIGMA_MIN_RATIO:g} of the smallest bin width, {name} >= {bound:.3g} {unit}; a "
            "narrower Gaussian is a one-hot target and overflows float32"
        )


def check_range(min_value: float, max_value: float, num_bins: int) -> None:
    """Raises ``ValueError`` unless ``min_value < max_value`` are finite and ``num_bins >= 2``.

    NumPy scalars are accepted (any integral ``num_bins`` and real ends that are not bools);
    other types raise ``TypeError``.

    Examples:
        >>> check_range(0.0, 1.0, 51)
        >>> check_range(1.0, 0.0, 51)
        Traceback (most recent call last):
        ...
        ValueError: min_value must be < max_value, got min_value=1.0, max_value=0.0
    """
    check_integer("num_bins", num_bins)
    if num_bins < 2:
        raise ValueError(f"num_bins must be an integer >= 2, got {num_bins}")
    for name, v in (("min_value", min_value), ("max_value", max_value)):
        check_real(name, v)
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
    if not min_value < max_value:
        raise ValueError(
            f"min_value must be < max_value, got min_value={min_value}, max_value={max_value}"
        )


def validate_support(
    support: Tensor | Sequence[float], name: str = "support", min_size: int = 3
) -> Tensor:
    """Checks a custom support and returns it as a 1-D float tensor.

    Args:
        support: Strictly increasing, finite values.
        name: The argument name used in error messages.
        min_size: Fewest entries allowed: 3 for edges (2 bins), 2 for atoms.

    Returns:
        A 1-D floating tensor (float32 unless ``support`` already was floating point).

    Examples:
        >>> validate_support([0, 1, 3])
        tensor([0., 1., 3.])
        >>> validate_support([0.0, 2.0, 1.0])
        Traceback (most recent call last):
        ...
        ValueError: support must be strictly increasing
    """
    t = torch.as_tensor(support)
    if not t.is_floating_point():
        t = t.to(torch.float32)
    if t.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {tuple(t.shape)}")
    if t.numel() < min_size:
        raise ValueError(f"{name} must have at least {min_size} entries, got {t.numel()}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite")
    if not bool((t[1:] > t[:-1]).all()):
        raise ValueError(f"{name} must be strictly increasing")
    return t.detach().clone()


def uniform_edges(
    min_value: float, max_value: float, num_bins: int, dtype: torch.dtype = torch.float32
) -> Tensor:
    """The ``num_bins + 1`` edges ``linspace(min_value, max_value, num_bins + 1)`` (Appendix A).

    Examples:
        >>> uniform_edges(0.0, 1.0, 4)
        tensor([0.0000, 0.2500, 0.5000, 0.7500, 1.0000])
    """
    check_range(min_value, max_value, num_bins)
    return torch.linspace(
        float(min_value), float(max_value), int(num_bins) + 1, dtype=torch.float64
    ).to(dtype)


def uniform_centers(
    min_value: float, max_value: float, num_bins: int, dtype: torch.dtype = torch.float32
) -> Tensor:
    """The ``num_bins`` atoms ``linspace(min_value, max_value, num_bins)`` (Two-Hot, C51).

    Examples:
        >>> uniform_centers(-1.0, 1.0, 5)
        tensor([-1.0000, -0.5000,  0.0000,  0.5000,  1.0000])
    """
    check_range(min_value, max_value, num_bins)
    return torch.linspace(
        float(min_value), float(max_value), int(num_bins), dtype=torch.float64
    ).to(dtype)


def bin_centers(edges: Tensor) -> Tensor:
    """Centres ``(e_i + e_{i+1}) / 2`` of the bins with the given edges, shape ``(K,)``.

    Examples:
        >>> bin_centers(torch.tensor([0.0, 1.0, 3.0]))
        tensor([0.5000, 2.0000])
    """
    return (edges[:-1] + edges[1:]) / 2


def transformed_edges(
    min_value: float,
    max_value: float,
    num_bins: int,
    transform: ValueTransform,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Edges uniform in a transformed space: ``transform.inverse(linspace(t(min), t(max), K+1))``.

    With :class:`~hlgauss_torch.transforms.SymlogTransform` the bins are narrow near 0 and wide
    for large magnitudes, a way to cover returns spanning orders of magnitude with few bins.
    :meth:`Support.from_transform` builds the same edges as a support that remembers
    ``transform``, so that HL-Gauss builds its Gaussian where these bins are uniform.

    Examples:
        >>> from hlgauss_torch.transforms import SymlogTransform
        >>> e = transformed_edges(-100.0, 100.0, 4, SymlogTransform())
        >>> [round(v, 3) for v in e.tolist()]
        [-100.0, -9.05, 0.0, 9.05, 100.0]
    """
    check_range(min_value, max_value, num_bins)
    lo = float(transform.forward(torch.tensor(float(min_value), dtype=torch.float64)))
    hi = float(transform.forward(torch.tensor(float(max_value), dtype=torch.float64)))
    values = _grid_values(lo, hi, num_bins + 1, transform, min_value, max_value)
    return validate_support(values.to(dtype), "transformed edges")


def _grid_values(
    u_lo: float, u_hi: float, n: int, transform: ValueTransform, lo: float, hi: float
) -> Tensor:
    """``transform.inverse(linspace(u_lo, u_hi, n))`` in float64, its ends set to ``lo, hi``.

    A grid symmetric about 0 (``u_lo == -u_hi``, ``lo == -hi``) gives values that are exactly
    symmetric (one half computed, the other its negation), so that a readout of symmetric
    probabilities on them can be exactly 0.
    """
    with torch.device("cpu"):
        grid = torch.linspace(u_lo, u_hi, n, dtype=torch.float64)
        values = transform.inverse(grid).to(torch.float64)
        values[0], values[-1] = float(lo), float(hi)
        if u_lo == -u_hi and lo == -hi:
            upper = values[n // 2 :].clone()
            if n % 2:
                upper[0] = 0.0  # the middle value
                values = torch.cat([-upper[1:].flip(0), upper])
            else:
                values = torch.cat([-upper.flip(0), upper])
    return values


def return_range(
    reward_min: float, reward_max: float, gamma: float, horizon: int | None = None
) -> tuple[float, float]:
    """Bounds of the discounted return ``sum_t gamma^t r_t`` given per-step reward bounds.

    Episodes may end at any step, so the range always contains 0:
    ``[min(0, r_min S), max(0, r_max S)]`` with ``S = (1 - gamma^H) / (1 - gamma)``
    (``1 / (1 - gamma)`` for an unbounded horizon ``H``).

    Args:
        reward_min: Smallest per-step reward.
        reward_max: Largest per-step reward.
        gamma: Discount in ``[0, 1]``; 1 requires a ``horizon``.
        horizon: Maximum episode length, if known.

    Returns:
        ``(v_min, v_max)``. :func:`padded_range` widens it so that HL-Gauss reads values at
        the ends without bias (optional).

    Examples:
        >>> return_range(0.0, 1.0, 0.99)  # CartPole: +1 per step
        (0.0, 100.0)
        >>> return_range(-1.0, 1.0, 0.9, horizon=10)
        (-6.513215599, 6.513215599)
    """
    if not reward_min <= reward_max:
        raise ValueError(f"reward_min must be <= reward_max, got {reward_min} > {reward_max}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if horizon is not None and horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if horizon is None:
        if gamma >= 1.0:
            raise ValueError("gamma = 1 needs a finite horizon")
        scale = 1.0 / (1.0 - gamma)
    elif gamma == 1.0:
        scale = float(horizon)
    else:
        scale = (1.0 - gamma**horizon) / (1.0 - gamma)
    lo, hi = min(0.0, reward_min * scale), max(0.0, reward_max * scale)
    if lo == hi:
        raise ValueError("rewards are all 0: the return range is a single point")
    return round(lo, 12), round(hi, 12)


def padded_range(
    min_value: float,
    max_value: float,
    num_bins: int,
    sigma_ratio: float = 0.75,
    n_sigma: float = 5.0,
) -> tuple[float, float]:
    """Widens ``[min_value, max_value]`` so that it lies ``n_sigma`` sigmas inside the support.

    HL-Gauss cannot represent values within about 1 sigma of the support's ends without bias:
    the Gaussian's mass beyond the end is folded back (clipped) or cut off (truncated), which
    pulls the readout inwards, by up to about 0.7 bins at the ends for ``sigma_ratio = 0.75``.
    Padding the support by ``n_sigma`` sigmas on each side removes this for every value in the
    original range (``n_sigma = 5`` leaves a bias below 1e-6 bins). The bin width becomes
    ``(max - min) / (num_bins - 2 n_sigma sigma_ratio)``.

    Returns:
        ``(new_min, new_max)`` to pass with the same ``num_bins`` and ``sigma_ratio``.

    Examples:
        >>> padded_range(-10.0, 10.0, 51, sigma_ratio=0.75, n_sigma=5.0)
        (-11.724137931, 11.724137931)
    """
    check_range(min_value, max_value, num_bins)
    if sigma_ratio <= 0 or n_sigma < 0:
        raise ValueError("sigma_ratio must be > 0 and n_sigma >= 0")
    usable = num_bins - 2.0 * n_sigma * sigma_ratio
    if usable <= 0:
        raise ValueError(
            f"num_bins={num_bins} is too small for a {n_sigma}-sigma margin at "
            f"sigma_ratio={sigma_ratio}: use more than {2 * n_sigma * sigma_ratio:g} bins"
        )
    width = (max_value - min_value) / usable
    margin = n_sigma * sigma_ratio * width
    return round(min_value - margin, 9), round(max_value + margin, 9)


SupportLike = Tensor | Sequence[float]
SupportKind = Literal["edges", "centers"]
_MIN_ENTRIES = {"edges": 3, "centers": 2}
_WORDS = {"edges": "bin edges", "centers": "bin centres"}


class Support:
    """One categorical support: its bins' edges or centres, and the geometry derived from them.

    An immutable value, built and validated once. A support is defined either by

    * ``K + 1`` **edges** (``kind == "edges"``): HL-Gauss's histogram bins, whose centres
      ``(e_i + e_{i+1}) / 2`` are read out; or by
    * ``K`` **centres** (``kind == "centers"``): the atoms of Two-Hot and C51, which have no
      edges (their targets interpolate between neighbouring atoms).

    The tensors live on the CPU, in float32 unless they were given in float64; a module that
    holds the support keeps copies on its own device as buffers. The derived numbers are
    Python floats, so that reading them never synchronises with a device.

    **The uniform space.** Every support of edges has a space in which its bins are uniform,
    its :attr:`grid` ``u_0 < ... < u_K`` with one width :attr:`grid_width`, and a map
    :meth:`to_grid` of values into it (increasing, with ``to_grid(e_i) = u_i``):

    * uniform edges: the values themselves (the identity, ``grid`` is ``None``);
    * edges built from a transform ``f`` (:meth:`from_transform`, :meth:`symexp`, or
      ``transform=`` with edges ``e_i = f^-1(u_i)``): ``f`` itself, ``u_i = f(e_i)``;
    * any other increasing edges: the piecewise-linear map through the edges,
      ``u = i + (y - e_i) / (e_{i+1} - e_i)`` for ``e_i <= y < e_{i+1}`` (bins of width 1),
      extended linearly beyond the ends with the end bins' widths.

    HL-Gauss builds its Gaussian there (see :class:`~hlgauss_torch.HLGaussLoss`), so that a
    ``sigma`` of 0.75 grid widths puts the target's mass on about six bins everywhere.

    Args:
        values: The defining tensor (strictly increasing and finite), as the constructors
            below build it; prefer :meth:`uniform`, :meth:`from_edges` or :meth:`from_centers`.
        kind: ``"edges"`` or ``"centers"``: what ``values`` are.
        transform: The map ``f`` (a :class:`~hlgauss_torch.transforms.ValueTransform`) in
            which ``values`` are uniform, ``values = f^-1(linspace(...))``, if they were built
            that way; checked against ``values`` (to the dtype's rounding).

    Examples:
        >>> s = Support.uniform(0.0, 1.0, 4)
        >>> s.edges, s.centers
        (tensor([0.0000, 0.2500, 0.5000, 0.7500, 1.0000]), tensor([0.1250, 0.3750, 0.6250, 0.8750]))
        >>> s.grow(above=2).max_value, s.spacing
        (1.5, 0.25)
        >>> Support.uniform(-1.0, 1.0, 3, kind="centers").centers
        tensor([-1.,  0.,  1.])
    """

    __slots__ = (
        "_centers", "_edges", "_grid", "_grid_width", "_hi", "_kind", "_lo", "_mean", "_min",
        "_on_device", "_spacing", "_transform", "_values",
    )  # fmt: skip

    def __init__(
        self, values: SupportLike, kind: SupportKind, *, transform: ValueTransform | None = None
    ) -> None:
        if kind not in _MIN_ENTRIES:
            raise ValueError(f"kind must be 'edges' or 'centers', got {kind!r}")
        if transform is not None and not (
            callable(getattr(transform, "forward", None))
            and callable(getattr(transform, "inverse", None))
        ):
            raise TypeError(
                f"transform must have forward and inverse methods (e.g. SymlogTransform()), got "
                f"{type(transform).__name__}"
            )
        with torch.device("cpu"):  # never on an ambient meta or GPU default device
            t = validate_support(values, kind, min_size=_MIN_ENTRIES[kind]).cpu()
            if t.dtype != torch.float64:
                t = t.to(torch.float32)
            t.requires_grad_(False)
            v = t.to(torch.float64)
            widths = v[1:] - v[:-1]
            self._kind: SupportKind = kind
            self._values = t
            self._edges = t if kind == "edges" else None
            self._centers = bin_centers(t) if kind == "edges" else t
            self._lo, self._hi = float(v[0]), float(v[-1])
            self._min = float(widths.min())
            self._mean = float(v[-1] - v[0]) / widths.numel()
            self._spacing = _uniform_spacing(v, t.dtype)
            self._transform = transform
            self._on_device: dict[tuple[str, torch.device, torch.dtype], Tensor] = {}
            uniform_width = self._mean if self._spacing is not None else None
            self._grid, self._grid_width = _grid(v, t.dtype, kind, uniform_width, transform)

    @classmethod
    def uniform(
        cls,
        min_value: float,
        max_value: float,
        num_bins: int,
        *,
        kind: SupportKind = "edges",
        dtype: torch.dtype = torch.float32,
    ) -> Support:
        """``num_bins`` uniform bins on ``[min_value, max_value]``.

        ``kind="edges"`` (HL-Gauss): edges ``linspace(min_value, max_value, K + 1)``, the
        paper's Appendix A. ``kind="centers"`` (Two-Hot, C51): atoms ``linspace(min_value,
        max_value, K)``.

        Raises:
            ValueError: For ends that are not finite with ``min_value < max_value``, fewer
                than 2 bins, or a range too narrow for ``K`` distinct values in ``dtype``.
            TypeError: For arguments that are not real numbers (``num_bins`` an integer).
        """
        make = uniform_edges if kind == "edges" else uniform_centers
        with torch.device("cpu"):
            values = make(min_value, max_value, num_bins, dtype)
        if not bool((values[1:] > values[:-1]).all()):
            raise ValueError(
                f"[{min_value}, {max_value}] is too narrow for {values.numel()} distinct "
                f"{_WORDS.get(kind, kind)} in {dtype}: adjacent ones round to the same number; "
                "use fewer bins or a wider range"
            )
        return cls(values, kind)

    @classmethod
    def from_edges(cls, edges: SupportLike, *, transform: ValueTransform | None = None) -> Support:
        """HL-Gauss bins from ``(K + 1,)`` strictly increasing, finite edges.

        ``transform``: the map in which the edges are uniform, if they were built as
        ``transform.inverse(linspace(...))`` (see the class's uniform space).
        """
        return cls(edges, "edges", transform=transform)

    @classmethod
    def from_centers(
        cls, centers: SupportLike, *, transform: ValueTransform | None = None
    ) -> Support:
        """Two-Hot / C51 atoms from ``(K,)`` strictly increasing, finite centres."""
        return cls(centers, "centers", transform=transform)

    @classmethod
    def from_transform(
        cls,
        min_value: float,
        max_value: float,
        num_bins: int,
        transform: ValueTransform,
        *,
        kind: SupportKind = "edges",
        dtype: torch.dtype = torch.float32,
    ) -> Support:
        """``num_bins`` bins on ``[min_value, max_value]``, uniform in ``transform``'s space.

        The edges (or atoms) are ``f^-1(linspace(f(min_value), f(max_value), n))`` with
        ``f = transform`` and ``n = K + 1`` (edges) or ``K`` (centres), computed in float64
        and rounded once; the ends are exactly ``min_value`` and ``max_value``, and a range
        symmetric about 0 gives exactly symmetric values. The support remembers ``transform``:
        HL-Gauss builds its Gaussian in ``f``'s space.

        Args:
            min_value: Lower end (value units).
            max_value: Upper end; must be > ``min_value``.
            num_bins: Number of bins ``K >= 2``.
            transform: An increasing map with an inverse, e.g.
                :class:`~hlgauss_torch.transforms.SymlogTransform`.
            kind: ``"edges"`` (HL-Gauss) or ``"centers"`` (Two-Hot, C51).
            dtype: float32 (default) or float64.

        Examples:
            >>> from hlgauss_torch.transforms import SymlogTransform
            >>> s = Support.from_transform(-3000.0, 3000.0, 101, SymlogTransform())
            >>> s.is_uniform, round(s.grid_width, 4), s.transform
            (False, 0.1585, SymlogTransform())
        """
        check_range(min_value, max_value, num_bins)
        if kind not in _MIN_ENTRIES:
            raise ValueError(f"kind must be 'edges' or 'centers', got {kind!r}")
        f64 = torch.float64
        u_lo = float(transform.forward(torch.tensor(float(min_value), dtype=f64)))
        u_hi = float(transform.forward(torch.tensor(float(max_value), dtype=f64)))
        if min_value == -max_value and abs(u_lo + u_hi) <= 1e-12 * abs(u_hi):
            u_lo = -u_hi  # an odd transform: keep the grid exactly symmetric
        n = int(num_bins) + (kind == "edges")
        values = _grid_values(u_lo, u_hi, n, transform, min_value, max_value)
        return cls(values.to(dtype), kind, transform=transform)

    @classmethod
    def symexp(
        cls,
        num_bins: int = 255,
        *,
        low: float = -20.0,
        high: float = 20.0,
        kind: SupportKind = "centers",
        dtype: torch.dtype = torch.float32,
    ) -> Support:
        """Bins uniform in symlog space: DreamerV3's support for values of unknown scale.

        ``symexp(linspace(low, high, n))`` with ``symexp(u) = sign(u) (exp(|u|) - 1)`` and
        ``n = K`` atoms (``kind="centers"``, DreamerV3's Two-Hot: 255 atoms over
        ``symexp(+-20) = +-4.85e8``) or ``K + 1`` edges (``kind="edges"``, for HL-Gauss),
        computed in float64 and rounded once; a symmetric range gives exactly symmetric
        values with 0 in the middle (odd ``n``). The bins are about ``0.16 (1 + |y|)`` wide
        at ``y`` for the defaults: fine near 0 and covering every practical return, so no
        range has to be chosen. Pair it with a zero-initialised output layer
        (:class:`~hlgauss_torch.CategoricalHead` does that for this support), which makes
        the first prediction exactly 0.

        Args:
            num_bins: Number of bins ``K >= 2`` (default 255, as DreamerV3).
            low: Lower end in symlog units (default -20).
            high: Upper end in symlog units (default 20); must be > ``low``.
            kind: ``"centers"`` (default; Two-Hot, C51) or ``"edges"`` (HL-Gauss).
            dtype: float32 (default) or float64.

        References:
            Hafner et al. 2023, "Mastering Diverse Domains through World Models",
            arXiv 2301.04104 (symlog, symexp-spaced Two-Hot bins, zero-initialised output).

        Examples:
            >>> s = Support.symexp(255)
            >>> s.num_bins, s.centers[127].item(), f"{s.max_value:.6g}"
            (255, 0.0, '4.85165e+08')
            >>> bool((s.centers == -s.centers.flip(0)).all())
            True
        """
        from .transforms import SymlogTransform, symexp

        check_range(low, high, num_bins)
        if kind not in _MIN_ENTRIES:
            raise ValueError(f"kind must be 'edges' or 'centers', got {kind!r}")
        f64 = torch.float64
        lo = float(symexp(torch.tensor(float(low), dtype=f64)))
        hi = float(symexp(torch.tensor(float(high), dtype=f64)))
        n = int(num_bins) + (kind == "edges")
        transform = SymlogTransform()
        values = _grid_values(float(low), float(high), n, transform, lo, hi)
        return cls(values.to(dtype), kind, transform=transform)

    @property
    def kind(self) -> SupportKind:
        """``"edges"`` (histogram bins) or ``"centers"`` (atoms): what defines the support."""
        return self._kind

    @property
    def edges(self) -> Tensor | None:
        """``(K + 1,)`` bin edges, or ``None`` for a support of atoms (a copy)."""
        return None if self._edges is None else self._edges.clone()

    @property
    def centers(self) -> Tensor:
        """``(K,)`` values the bins stand for: the bin centres, or the atoms (a copy)."""
        return self._centers.clone()

    @property
    def values(self) -> Tensor:
        """The defining tensor: the edges, or the centres (a copy)."""
        return self._values.clone()

    @property
    def widths(self) -> Tensor:
        """Widths of the bins (``(K,)``), or the spacings of the atoms (``(K - 1,)``)."""
        return self._values[1:] - self._values[:-1]

    @property
    def dtype(self) -> torch.dtype:
        """The tensors' dtype (float32, or float64 when given in float64)."""
        return self._values.dtype

    @property
    def num_bins(self) -> int:
        """Number of bins ``K`` (the logits' last dimension)."""
        return int(self._centers.numel())

    @property
    def min_value(self) -> float:
        """The lower bound: the first edge, or the first atom."""
        return self._lo

    @property
    def max_value(self) -> float:
        """The upper bound: the last edge, or the last atom."""
        return self._hi

    @property
    def min_width(self) -> float:
        """The narrowest bin's width (or the closest atoms' spacing)."""
        return self._min

    @property
    def mean_width(self) -> float:
        """``(max_value - min_value)`` over the number of bins (or of atom spacings)."""
        return self._mean

    @property
    def is_uniform(self) -> bool:
        """Whether the bins are uniform (to the dtype's rounding)."""
        return self._spacing is not None

    @property
    def spacing(self) -> float | None:
        """The uniform bin width (or atom spacing); ``None`` for non-uniform supports."""
        return self._spacing

    @property
    def transform(self) -> ValueTransform | None:
        """The map in which the values are uniform, if the support was built with one."""
        return self._transform

    @property
    def grid(self) -> Tensor | None:
        """``(K + 1,)`` edges in the support's uniform space (a copy); ``None`` when uniform.

        ``None`` as well for a support of centres, whose targets do not use it.

        Examples:
            >>> Support.from_edges([0.0, 1.0, 3.0, 7.0]).grid
            tensor([0., 1., 2., 3.])
            >>> Support.symexp(4, kind="edges").grid
            tensor([-20., -10.,   0.,  10.,  20.])
            >>> Support.uniform(0.0, 1.0, 4).grid is None
            True
        """
        return None if self._grid is None else self._grid.clone()

    @property
    def grid_width(self) -> float:
        """The bins' width in the uniform space (:attr:`spacing` for uniform bins).

        For non-uniform bins, the grid's: in the transform's units, or 1 for the
        piecewise-linear map.
        """
        return self._grid_width

    def grid_on(self, device: torch.device | str, dtype: torch.dtype) -> Tensor:
        """:attr:`grid` on ``device`` in ``dtype``, copied once per device and dtype.

        Raises:
            ValueError: For a support without a grid (uniform, or of centres).

        Examples:
            >>> s = Support.from_edges([0.0, 1.0, 3.0])
            >>> s.grid_on("cpu", torch.float64)
            tensor([0., 1., 2.], dtype=torch.float64)
        """
        if self._grid is None:
            raise ValueError(f"{self!r} has no grid: its bins are uniform already")
        return self._cached("grid", self._grid, torch.device(device), dtype)

    def _cached(self, name: str, t: Tensor, device: torch.device, dtype: torch.dtype) -> Tensor:
        key = (name, device, dtype)
        out = self._on_device.get(key)
        if out is None:
            out = self._on_device[key] = t.to(device=device, dtype=dtype)
        return out

    def to_grid(self, y: Tensor, edges: Tensor | None = None) -> Tensor:
        """Maps values ``y`` (any shape) into the support's uniform space (see the class).

        Args:
            y: Values in value units, floating point; NaN stays NaN and ``+-inf`` stays
                ``+-inf``.
            edges: The support's edges on ``y``'s device, if at hand (a module's buffer),
                for the piecewise-linear map; else they are copied there once.

        Returns:
            ``u`` of ``y``'s shape and dtype, with ``to_grid(edges) = grid``.

        Examples:
            >>> s = Support.from_edges([0.0, 1.0, 3.0])
            >>> s.to_grid(torch.tensor([0.5, 2.0, 4.0]))
            tensor([0.5000, 1.5000, 2.5000])
        """
        if self._kind != "edges" or self._grid is None:
            return y
        if self._transform is not None:
            return self._transform.forward(y).to(y.dtype)
        if edges is None:
            edges = self._cached("values", self._values, y.device, y.dtype)
        e = edges.to(y.dtype)
        k = e.numel() - 1
        idx = torch.bucketize(torch.nan_to_num(y, nan=0.0).contiguous(), e[1:-1].contiguous())
        idx = idx.clamp_(0, k - 1)
        lo = e[idx]
        width = e[idx + 1] - lo
        return (y - lo) / width + idx.to(y.dtype)

    def grow(self, below: int = 0, above: int = 0) -> Support:
        """A support with ``below`` / ``above`` more bins of the same width at its ends.

        The old edges (or centres) keep their exact values; the new ones are
        ``min_value - j w`` and ``max_value + j w``, computed in float64 and rounded once.

        Raises:
            ValueError: For a negative count, or a non-uniform support, where the width of
                the new bins would be a guess (build the wider support explicitly with
                :meth:`from_edges` / :meth:`from_centers`).

        Examples:
            >>> Support.uniform(0.0, 1.0, 2).grow(below=1).edges
            tensor([-0.5000,  0.0000,  0.5000,  1.0000])
        """
        for name, count in (("below", below), ("above", above)):
            check_integer(name, count)
            if count < 0:
                raise ValueError(f"{name} must be >= 0, got {count}")
        if not (below or above):
            return self
        if self._spacing is None:
            w = self.widths
            raise ValueError(
                f"cannot grow a non-uniform support (bin widths from {float(w.min()):.6g} to "
                f"{float(w.max()):.6g}): the new bins' width is ambiguous; build the wider "
                f"support explicitly with Support.from_{self._kind}(...)"
            )
        v = self._values.to(torch.float64)
        f64 = torch.float64
        lo = v[0] - self._spacing * torch.arange(below, 0, -1, dtype=f64, device="cpu")
        hi = v[-1] + self._spacing * torch.arange(1, above + 1, dtype=f64, device="cpu")
        grown = torch.cat([lo.to(self.dtype), self._values, hi.to(self.dtype)])
        return Support(grown, self._kind)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Support):
            return NotImplemented
        return (
            self._kind == other._kind
            and torch.equal(self._values, other._values)
            and self._transform == other._transform
        )

    def __hash__(self) -> int:
        return hash((self._kind, tuple(self._values.tolist()), repr(self._transform)))

    def __repr__(self) -> str:
        shape = f"uniform, spacing={self._spacing:.6g}" if self._spacing else "non-uniform"
        if self._transform is not None:
            shape += f", transform={self._transform!r}"
        return (
            f"Support(kind={self._kind!r}, num_bins={self.num_bins}, min_value="
            f"{self.min_value:g}, max_value={self.max_value:g}, {shape})"
        )


def _uniform_spacing(values: Tensor, dtype: torch.dtype) -> float | None:
    """The spacing of float64 ``values`` when they are ``linspace`` to ``dtype``'s rounding.

    Uniform supports take an arithmetic bin lookup, which needs to be right only to within
    rounding (the kernels and the windowed targets allow for it).
    """
    lo, hi, n = float(values[0]), float(values[-1]), values.numel()
    ref = torch.linspace(lo, hi, n, dtype=torch.float64)
    tol = 4.0 * torch.finfo(dtype).eps * max(abs(lo), abs(hi))
    if float((values - ref).abs().max()) > tol:
        return None
    return (hi - lo) / (n - 1)


def _grid(
    values: Tensor,
    dtype: torch.dtype,
    kind: SupportKind,
    uniform_width: float | None,
    transform: ValueTransform | None,
) -> tuple[Tensor | None, float]:
    """The uniform space's edges (``None`` for uniform bins or centres) and their width.

    ``values`` in float64; ``uniform_width`` the bins' width when they are uniform. With a
    ``transform``, the grid is ``linspace(f(e_0), f(e_K), K + 1)`` after checking that
    ``f(values)`` is that grid to ``dtype``'s rounding.
    """
    n = values.numel()
    if transform is not None:
        u = transform.forward(values).to(torch.float64)
        if not bool(torch.isfinite(u).all()) or _uniform_spacing(u, dtype) is None:
            raise ValueError(
                f"the values are not uniform in {transform!r}'s space: pass transform= only "
                "for values built as transform.inverse(linspace(...)) (Support.from_transform)"
            )
        lo, hi = float(u[0]), float(u[-1])
    if uniform_width is not None or kind != "edges":
        if transform is None:
            mean = float(values[-1] - values[0]) / (n - 1)
            width = uniform_width if uniform_width is not None else mean
        else:
            width = (hi - lo) / (n - 1)
        return None, float(width)
    if transform is None:  # the piecewise-linear map: bin i is [i, i + 1]
        lo, hi = 0.0, float(n - 1)
    grid = torch.linspace(lo, hi, n, dtype=torch.float64, device="cpu").to(dtype)
    return grid, (hi - lo) / (n - 1)


class SupportModule(torch.nn.Module):
    """A module that owns a :class:`Support` and keeps its tensors as buffers.

    The base of the losses, the projection and the head (not part of the public API).
    ``module.support`` returns the support; assigning a new one re-registers the buffers
    named in ``_support_buffers`` (on the module's device, in at least float32) and calls
    :meth:`_support_changed`, so whatever derives from the support follows it. Assigning
    one of those buffers (``loss.edges = t``) assigns the support they define.
    ``load_state_dict`` rebuilds the support from the loaded buffer, so a state dict with
    another number of bins loads (and a corrupt one is refused with the reason).

    ``model.half()`` or ``model.to(torch.bfloat16)`` casts every floating-point buffer. For a
    support that would round the bin edges, centres or atoms (bfloat16 keeps 3 significant
    digits: 9.602 becomes 9.625), silently changing targets and readouts, while the losses
    compute in float32 anyway. The support buffers therefore follow device moves and casts to
    float32 or wider, but keep their values and dtype when cast to a narrower float.
    """

    _support_buffers: tuple[str, ...] = ()
    #: the support kind this module needs (``None``: either; a head reads the centres)
    _support_kind: ClassVar[SupportKind | None] = None
    _support: Support

    @property
    def support(self) -> Support:
        """The :class:`Support`; assign a new one to change it (what derives from it follows)."""
        return self._support

    @support.setter
    def support(self, value: Support) -> None:
        self._set_support(value)

    def _set_support(self, support: Support, dtype: torch.dtype | None = None) -> None:
        name = type(self).__name__
        if not isinstance(support, Support):
            raise TypeError(
                f"{name}.support must be a hlgauss_torch.Support, got {type(support).__name__}: "
                "build one with Support.uniform(...), Support.from_edges(...) or "
                "Support.from_centers(...)"
            )
        need = self._support_kind
        if need is not None and support.kind != need:
            raise ValueError(
                f"{name} needs a support of {_WORDS[need]} (Support.uniform(..., kind={need!r}) "
                f"or Support.from_{need}(...)), got one of {_WORDS[support.kind]}"
            )
        self._check_support(support)
        current = self._buffers.get("centers")
        device = current.device if current is not None else torch.empty(()).device
        if dtype is None:
            dtype = support.dtype
            if current is not None and current.dtype.itemsize > dtype.itemsize:
                dtype = current.dtype  # a module cast to float64 stays in float64
        for buffer in self._support_buffers:
            values = support._centers if buffer == "centers" else support._values
            self.register_buffer(buffer, values.to(device=device, dtype=dtype, copy=True))
        self.__dict__["_support"] = support
        self._support_changed()

    def _check_support(self, support: Support) -> None:
        """Raises if this module cannot use ``support`` (before anything changes)."""

    def _support_changed(self) -> None:
        """Re-derives what depends on the support (called after each assignment)."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in self._support_buffers and "_support" in self.__dict__:
            self._assign_buffer(name, value)
            return
        super().__setattr__(name, value)

    def _assign_buffer(self, name: str, value: Any) -> None:
        """``module.<buffer> = t``: the support ``t`` defines, or ``t`` if it is the derived one."""
        defining = "edges" if "edges" in self._support_buffers else "centers"
        if name == defining:
            self.support = Support(value, self._support.kind if defining == "edges" else "centers")
            return
        current = self._buffers[name]
        if (
            isinstance(value, Tensor)
            and current is not None
            and torch.equal(value.to(current), current)
        ):
            return  # the centres these edges already imply
        raise AttributeError(
            f"{type(self).__name__}.{name} are derived from its {defining}: assign "
            f"module.support (or module.{defining}) instead"
        )

    def _load_from_state_dict(
        self,
        state_dict: dict[str, Any],
        prefix: str,
        local_metadata: dict[str, Any],
        strict: bool,
        missing_keys: list[str],
        unexpected_keys: list[str],
        error_msgs: list[str],
    ) -> None:
        if "_support" in self.__dict__:
            self._load_support(state_dict, prefix, error_msgs)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def _load_support(self, state_dict: dict[str, Any], prefix: str, errors: list[str]) -> None:
        """Rebuilds the support from the state dict's defining buffer, if it holds one."""
        defining = "edges" if "edges" in self._support_buffers else "centers"
        value = state_dict.get(prefix + defining)
        if not isinstance(value, Tensor) or value.device.type == "meta":
            return
        kind = self._support.kind if defining == "edges" else "centers"
        current = self._buffers[defining]
        dtype = value.dtype if current is None else current.dtype
        try:
            loaded = value.detach().to("cpu", dtype)
            support = Support(loaded, kind)
            transform = self._support.transform
            if transform is not None:  # the same construction, if the loaded values fit it
                with contextlib.suppress(ValueError):
                    support = Support(loaded, kind, transform=transform)
            self._set_support(support, dtype=dtype)
        except (ValueError, TypeError) as e:
            errors.append(f"cannot load {prefix}{defining} into {type(self).__name__}: {e}")

    def _apply(self, fn: Any, recurse: bool = True) -> Any:
        kept = {n: self._buffers[n] for n in self._support_buffers if n in self._buffers}
        out = super()._apply(fn, recurse)
        for name, old in kept.items():
            new = self._buffers[name]
            if old is None or new is None or new.dtype == old.dtype:
                continue
            if new.dtype.is_floating_point and new.dtype.itemsize < 4:
                self._buffers[name] = old.to(device=new.device)
        return out
