"""``nn.Module`` losses: thin wrappers that hold the support and call :mod:`.functional`.

``loss = HLGaussLoss(min_value, max_value, num_bins)(logits, target)`` replaces
``loss = F.mse_loss(pred, target)``: the model outputs ``K`` logits instead of one number, and
:meth:`HLGaussLoss.value` reads the prediction back out.

Every constant (edges, atoms, bin centres) is a registered buffer, so ``.to(device)``,
``.double()`` and ``state_dict()`` treat it like any parameter; no constructor draws random
numbers. Computation is in at least float32 whatever the logits' dtype.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from torch import Tensor

from . import functional as F
from .functional import NanPolicy, OutOfRange, Reduction
from .support import (
    _SupportModule,
    bin_centers,
    check_range,
    uniform_edges,
    uniform_locations,
    validate_support,
)

__all__ = ["C51Loss", "CategoricalProjection", "HLGaussLoss", "TwoHotLoss"]

SupportLike = Tensor | Sequence[float]


def _resolve_support(
    min_value: float | None,
    max_value: float | None,
    num_bins: int | None,
    support: SupportLike | None,
    make: Callable[[float, float, int], Tensor],
    kind: str,
) -> Tensor:
    """Builds the uniform support or checks a custom one."""
    if support is not None:
        if num_bins is not None or min_value is not None or max_value is not None:
            raise ValueError(
                f"pass either min_value, max_value and num_bins or support={kind}, not both"
            )
        return validate_support(support, "support", min_size=3 if kind == "bin edges" else 2)
    if min_value is None or max_value is None or num_bins is None:
        raise ValueError(
            f"min_value, max_value and num_bins are required (or support= a 1-D tensor of {kind})"
        )
    check_range(min_value, max_value, num_bins)
    out = make(float(min_value), float(max_value), num_bins)
    if not bool((out[1:] > out[:-1]).all()):
        raise ValueError(
            f"[{min_value}, {max_value}] is too narrow for {out.numel()} distinct {kind} in "
            f"{out.dtype}: adjacent {kind} round to the same number; use fewer bins or a wider "
            f"range"
        )
    return out


def _refresh_after_load(module: _CategoricalLoss, incompatible_keys: Any) -> None:
    module._refresh()


class _CategoricalLoss(_SupportModule):
    """Shared readout, buffers and validation for the categorical losses."""

    support: Tensor
    centers: Tensor
    _support_buffers = ("support", "centers")

    def __init__(self, reduction: Reduction) -> None:
        super().__init__()
        F.check_choice("reduction", reduction, F._REDUCTIONS)
        self.reduction: Reduction = reduction
        # Cached Python numbers derived from the buffers (window size, uniform spacing) are
        # recomputed after ``load_state_dict``, so loading another support cannot leave them
        # stale.
        self.register_load_state_dict_post_hook(_refresh_after_load)

    def _register(self, support: Tensor, centers: Tensor) -> None:
        self.register_buffer("support", support)
        self.register_buffer("centers", centers)

    def _refresh(self) -> None:
        """Recomputes the cached numbers from the buffers (after ``load_state_dict``)."""

    @property
    def num_bins(self) -> int:
        """Number of bins ``K`` (the logits' last dimension)."""
        return int(self.centers.numel())

    @property
    def min_value(self) -> float:
        """Lower end of the support, in value units."""
        return float(self.support[0])

    @property
    def max_value(self) -> float:
        """Upper end of the support, in value units."""
        return float(self.support[-1])

    def transform_from_probs(self, probs: Tensor) -> Tensor:
        """Expected value ``sum_i p_i c_i`` of ``(*batch, K)`` probabilities -> ``(*batch)``."""
        return F.probs_to_value(probs, self.centers)

    def value(self, logits: Tensor) -> Tensor:
        """Predicted value ``sum_i softmax(logits)_i c_i``: ``(*batch, K) -> (*batch)``."""
        return F.expected_value(logits, self.centers)

    def out_of_support_fraction(self, target: Tensor) -> Tensor:
        """Fraction of ``target`` outside the support, a 0-d tensor (no device sync)."""
        return F.out_of_support_fraction(target, self.support[0], self.support[-1])


class HLGaussLoss(_CategoricalLoss):
    """Histogram loss with a Gaussian target, HL-Gauss (paper §3.1; Imani & White 2018).

    The target ``y`` becomes ``p_i = Phi((e_{i+1} - y) / sigma) - Phi((e_i - y) / sigma)``
    over ``K`` bins with edges ``e = linspace(min_value, max_value, K + 1)`` (the paper's
    Appendix A), renormalised over the support; the loss is the cross-entropy of the logits
    against ``p``. The prediction is read out at the bin centres.

    Args:
        min_value: Lower end of the support (value units).
        max_value: Upper end of the support; must be > ``min_value``.
        num_bins: Number of bins ``K >= 2``.
        sigma: Gaussian standard deviation in value units; default ``sigma_ratio * bin_width``.
        sigma_ratio: ``sigma / bin_width`` when ``sigma`` is not given (default 0.75, the
            paper's Table 4; mass on about 6 bins). For custom edges the mean width is used.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        support: Instead of the three range arguments, ``(K + 1,)`` strictly increasing edges.
        out_of_range: ``"clip"`` (default): targets outside the support are clipped to its
            ends. ``"truncate"``: the paper's listing (Gaussian renormalised over the support),
            computed without its NaN.
        nan_policy: ``"raise"`` (default) or ``"ignore"`` (NaN targets are masked out).
        validate_args: ``False`` skips the NaN check, which costs one device sync per call.

    Shape:
        - logits: ``(*batch, K)``; target: ``(*batch)`` or ``(*batch, 1)``.
        - output: scalar, or ``(*batch)`` with ``reduction="none"``.

    Values within about ``sigma`` of the ends are read out with a bias towards the inside
    (up to about 0.7 bins at the ends for ``sigma_ratio = 0.75``): widen the support with
    :func:`hlgauss_torch.support.padded_range` if such values matter.

    Examples:
        >>> import torch
        >>> loss_fn = HLGaussLoss(min_value=-10.0, max_value=10.0, num_bins=51)
        >>> logits = torch.randn(32, 51, requires_grad=True)
        >>> loss = loss_fn(logits, torch.randn(32))
        >>> loss.backward()
        >>> loss_fn.value(logits).shape
        torch.Size([32])
        >>> y = torch.tensor([1.5])
        >>> torch.allclose(loss_fn.transform_from_probs(loss_fn.transform_to_probs(y)), y)
        True
    """

    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        sigma: float | None = None,
        sigma_ratio: float = 0.75,
        reduction: Reduction = "mean",
        *,
        support: SupportLike | None = None,
        out_of_range: OutOfRange = "clip",
        nan_policy: NanPolicy = "raise",
        validate_args: bool = True,
    ) -> None:
        super().__init__(reduction)
        F.check_choice("out_of_range", out_of_range, F._OUT_OF_RANGE)
        F.check_choice("nan_policy", nan_policy, F._NAN_POLICIES)
        edges = _resolve_support(
            min_value, max_value, num_bins, support, uniform_edges, "bin edges"
        )
        k = edges.numel() - 1
        mean_width = float(edges[-1] - edges[0]) / k
        if sigma is None:
            if not (math.isfinite(sigma_ratio) and sigma_ratio > 0):
                raise ValueError(f"sigma_ratio must be a finite number > 0, got {sigma_ratio}")
            sigma = sigma_ratio * mean_width
        elif not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma must be a finite number > 0 (value units), got {sigma}")
        self.sigma = float(sigma)
        self.out_of_range: OutOfRange = out_of_range
        self.nan_policy: NanPolicy = nan_policy
        self.validate_args = validate_args
        # Uniform edges (built from the range) take the arithmetic fast path.
        self._is_uniform = support is None
        self._register(edges, bin_centers(edges))
        self._refresh()

    def _refresh(self) -> None:
        """Window size, smallest width and uniform spacing from ``support`` and ``sigma``."""
        edges = self.support
        k = edges.numel() - 1
        self._min_width = F._min_width(edges)
        self._window = F._window_size(self.sigma, self._min_width, k)
        lo, hi = float(edges[0]), float(edges[-1])
        self._uniform = (lo, (hi - lo) / k) if self._is_uniform else None

    def get_extra_state(self) -> dict[str, Any]:
        """``sigma`` and whether the edges are uniform, saved in ``state_dict``."""
        return {"sigma": self.sigma, "uniform": self._is_uniform}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores what :meth:`get_extra_state` saved (the cache is refreshed afterwards)."""
        self.sigma = float(state["sigma"])
        self._is_uniform = bool(state["uniform"])

    @property
    def sigma_ratio(self) -> float:
        """``sigma`` divided by the mean bin width."""
        return self.sigma * self.num_bins / (self.max_value - self.min_value)

    def forward(
        self,
        logits: Tensor,
        target: Tensor,
        weight: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Cross-entropy of ``logits (*batch, K)`` against HL-Gauss targets of ``target``.

        See :func:`hlgauss_torch.functional.hl_gauss_loss` for ``weight`` and ``mask``.
        """
        return F.hl_gauss_loss(
            logits,
            target,
            self.support,
            self.sigma,
            reduction=self.reduction,
            weight=weight,
            mask=mask,
            out_of_range=self.out_of_range,
            nan_policy=self.nan_policy,
            validate_args=self.validate_args,
            window=self._window,
            min_width=self._min_width,
            uniform=self._uniform,
        )

    def transform_to_probs(self, target: Tensor) -> Tensor:
        """HL-Gauss target distribution ``(*batch) -> (*batch, K)`` (paper Appendix A)."""
        return F.hl_gauss_probs(
            target,
            self.support,
            self.sigma,
            out_of_range=self.out_of_range,
            min_width=self._min_width,
        )

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return (
            f"min_value={self.min_value:g}, max_value={self.max_value:g}, "
            f"num_bins={self.num_bins}, sigma={self.sigma:.6g}, reduction={self.reduction!r}, "
            f"out_of_range={self.out_of_range!r}"
        )


class TwoHotLoss(_CategoricalLoss):
    """Two-Hot cross-entropy (paper §3.1; Schrittwieser et al. 2020, MuZero).

    ``K`` atoms ``z = linspace(min_value, max_value, K)``; a target between ``z_i`` and
    ``z_{i+1}`` puts ``(z_{i+1} - y) / dz`` on ``z_i`` and ``(y - z_i) / dz`` on ``z_{i+1}``,
    so the distribution's mean is exactly ``y`` for every target in ``[min_value, max_value]``.
    Targets outside are clipped to the nearest end.

    Args:
        min_value, max_value, num_bins: The atoms' range and count (``K >= 2``).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        support: Instead of the range, ``(K,)`` strictly increasing atoms.
        nan_policy, validate_args: As in :class:`HLGaussLoss`.

    Examples:
        >>> import torch
        >>> loss_fn = TwoHotLoss(0.0, 100.0, 101)
        >>> loss_fn.transform_from_probs(loss_fn.transform_to_probs(torch.tensor([42.42])))
        tensor([42.4200])
    """

    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        reduction: Reduction = "mean",
        *,
        support: SupportLike | None = None,
        nan_policy: NanPolicy = "raise",
        validate_args: bool = True,
    ) -> None:
        super().__init__(reduction)
        F.check_choice("nan_policy", nan_policy, F._NAN_POLICIES)
        atoms = _resolve_support(
            min_value, max_value, num_bins, support, uniform_locations, "atoms"
        )
        self.nan_policy: NanPolicy = nan_policy
        self.validate_args = validate_args
        self._is_uniform = support is None
        self._register(atoms, atoms.clone())
        self._refresh()

    def _refresh(self) -> None:
        """Uniform spacing from ``support`` (atoms built from the range take the fast path)."""
        lo, hi = float(self.support[0]), float(self.support[-1])
        self._uniform = (lo, (hi - lo) / (self.num_bins - 1)) if self._is_uniform else None

    def get_extra_state(self) -> dict[str, Any]:
        """Whether the atoms are uniform, saved in ``state_dict``."""
        return {"uniform": self._is_uniform}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores what :meth:`get_extra_state` saved (the cache is refreshed afterwards)."""
        self._is_uniform = bool(state["uniform"])

    def forward(
        self,
        logits: Tensor,
        target: Tensor,
        weight: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Cross-entropy of ``logits (*batch, K)`` against the Two-Hot targets of ``target``."""
        return F.two_hot_loss(
            logits,
            target,
            self.support,
            reduction=self.reduction,
            weight=weight,
            mask=mask,
            nan_policy=self.nan_policy,
            validate_args=self.validate_args,
            uniform=self._uniform,
        )

    def transform_to_probs(self, target: Tensor) -> Tensor:
        """Two-Hot distribution ``(*batch) -> (*batch, K)``."""
        return F.two_hot_probs(target, self.support)

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return (
            f"min_value={self.min_value:g}, max_value={self.max_value:g}, "
            f"num_bins={self.num_bins}, reduction={self.reduction!r}"
        )


class CategoricalProjection(_SupportModule):
    """C51's categorical projection of the distributional Bellman target (paper §3.2, eq. 3.4).

    Args:
        min_value, max_value, num_bins: Atoms ``linspace(min_value, max_value, K)``.
        support: Instead of the range, ``(K,)`` strictly increasing atoms.

    Shape:
        ``forward(next_probs (*batch, K), rewards (*batch), discounts float | (*batch),
        dones (*batch)) -> (*batch, K)``; ``(*batch, 1)`` is accepted for the 1-D inputs.

    Examples:
        >>> import torch
        >>> proj = CategoricalProjection(-10.0, 10.0, 51)
        >>> q = torch.softmax(torch.randn(4, 51), -1)
        >>> target = proj(q, torch.ones(4), 0.99, torch.tensor([0, 0, 1, 0]))
        >>> torch.allclose(target.sum(-1), torch.ones(4))
        True
    """

    atoms: Tensor
    _support_buffers = ("atoms",)

    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        *,
        support: SupportLike | None = None,
    ) -> None:
        super().__init__()
        atoms = _resolve_support(
            min_value, max_value, num_bins, support, uniform_locations, "atoms"
        )
        self.register_buffer("atoms", atoms)

    @property
    def num_bins(self) -> int:
        """Number of atoms ``K``."""
        return int(self.atoms.numel())

    def forward(
        self, next_probs: Tensor, rewards: Tensor, discounts: Tensor | float, dones: Tensor
    ) -> Tensor:
        """Projects ``rewards + discounts * (1 - dones) * Z'`` onto the atoms."""
        return F.categorical_projection(next_probs, rewards, discounts, dones, self.atoms)

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return (
            f"min_value={float(self.atoms[0]):g}, max_value={float(self.atoms[-1]):g}, "
            f"num_bins={self.num_bins}"
        )


class C51Loss(_CategoricalLoss):
    """Cross-entropy against a categorical target distribution, as in C51 (paper §3.2).

    Build the target with :meth:`project` (or :class:`CategoricalProjection`) from the target
    network's next-state probabilities, then call the loss with it.

    Args:
        min_value, max_value, num_bins: Atoms ``linspace(min_value, max_value, K)``.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        support: Instead of the range, ``(K,)`` strictly increasing atoms.

    Shape:
        ``forward(logits (*batch, K), target_probs (*batch, K))``.

    Examples:
        >>> import torch
        >>> loss_fn = C51Loss(-10.0, 10.0, 51)
        >>> next_probs = torch.softmax(torch.randn(4, 51), -1)
        >>> target = loss_fn.project(next_probs, torch.ones(4), 0.99, torch.zeros(4))
        >>> loss = loss_fn(torch.randn(4, 51, requires_grad=True), target)
    """

    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        reduction: Reduction = "mean",
        *,
        support: SupportLike | None = None,
    ) -> None:
        super().__init__(reduction)
        atoms = _resolve_support(
            min_value, max_value, num_bins, support, uniform_locations, "atoms"
        )
        self._register(atoms, atoms.clone())

    def forward(
        self,
        logits: Tensor,
        target_probs: Tensor,
        weight: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Cross-entropy of ``logits (*batch, K)`` against ``target_probs (*batch, K)``."""
        return F.cross_entropy_with_probs(
            logits, target_probs, reduction=self.reduction, weight=weight, mask=mask
        )

    def project(
        self, next_probs: Tensor, rewards: Tensor, discounts: Tensor | float, dones: Tensor
    ) -> Tensor:
        """C51 target distribution; see :func:`hlgauss_torch.functional.categorical_projection`."""
        return F.categorical_projection(next_probs, rewards, discounts, dones, self.support)

    def transform_to_probs(self, target: Tensor) -> Tensor:
        """Projection of a point mass at ``target`` onto the atoms (= Two-Hot): ``(*batch, K)``."""
        return F.two_hot_probs(target, self.support)

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return (
            f"min_value={self.min_value:g}, max_value={self.max_value:g}, "
            f"num_bins={self.num_bins}, reduction={self.reduction!r}"
        )
