"""Bin geometry: uniform and custom supports, and helpers to choose a range.

The support is the range ``[min_value, max_value]`` a categorical prediction covers. Its bins
appear in the paper (Farebrother et al. 2024, §3) in two forms, named the same way on every
loss, head and projection:

* **edges** ``e_0 < ... < e_K`` of K histogram bins (HL-Gauss, §3.1), whose **centers**
  ``(e_i + e_{i+1}) / 2`` are used for the readout;
* **centers** ``z_0 < ... < z_{K-1}`` alone, the atoms of Two-Hot (§3.1) and C51 (§3.2),
  where the readout is ``sum_i p_i z_i`` (:func:`uniform_centers` builds uniform ones).

All tensors here are 1-D; the losses keep them as buffers.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor

from .transforms import ValueTransform

__all__ = [
    "SIGMA_MIN_RATIO",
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


def uniform_locations(
    min_value: float, max_value: float, num_bins: int, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Deprecated name of :func:`uniform_centers` (the package calls atoms ``centers``)."""
    from ._deprecation import warn

    warn("uniform_locations", "uniform_centers")
    return uniform_centers(min_value, max_value, num_bins, dtype)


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

    Examples:
        >>> from hlgauss_torch.transforms import SymlogTransform
        >>> e = transformed_edges(-100.0, 100.0, 4, SymlogTransform())
        >>> [round(v, 3) for v in e.tolist()]
        [-100.0, -9.05, 0.0, 9.05, 100.0]
    """
    check_range(min_value, max_value, num_bins)
    lo = transform.forward(torch.tensor(float(min_value), dtype=torch.float64))
    hi = transform.forward(torch.tensor(float(max_value), dtype=torch.float64))
    grid = torch.linspace(float(lo), float(hi), num_bins + 1, dtype=torch.float64)
    edges = transform.inverse(grid)
    edges[0], edges[-1] = float(min_value), float(max_value)
    return validate_support(edges.to(dtype), "transformed edges")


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


class SupportModule(torch.nn.Module):
    """A module whose support buffers keep at least float32 under ``.half()`` and friends.

    The base of the losses, the head and the SB3 policies (not part of the public API). It
    also loads state dicts saved under the earlier names of its buffers (``_renamed_buffers``).

    ``model.half()`` or ``model.to(torch.bfloat16)`` casts every floating-point buffer. For a
    support that would round the bin edges, centres or atoms (bfloat16 keeps 3 significant
    digits: 9.602 becomes 9.625), silently changing targets and readouts, while the losses
    compute in float32 anyway. The buffers named in ``_support_buffers`` therefore follow
    device moves and casts to float32 or wider, but keep their values and dtype when cast to
    a narrower float.
    """

    _support_buffers: tuple[str, ...] = ()
    #: ``{old: new}`` buffer names: a state dict saved under an old name loads into the new one
    _renamed_buffers: ClassVar[Mapping[str, str]] = {}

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
        for old, new in self._renamed_buffers.items():
            if prefix + old in state_dict:  # the old name holds the values that were used
                state_dict[prefix + new] = state_dict.pop(prefix + old)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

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
