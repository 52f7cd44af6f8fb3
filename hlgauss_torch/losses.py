"""``nn.Module`` losses: thin wrappers that hold a support and call :mod:`.functional`.

``loss = HLGaussLoss(min_value, max_value, num_bins)(logits, target)`` replaces
``loss = F.mse_loss(pred, target)``: the model outputs ``K`` logits instead of one number, and
:meth:`HLGaussLoss.value_from_logits` reads the prediction back out.

The words are the same on every loss, the projection and :class:`~hlgauss_torch.CategoricalHead`:
``edges`` are the ``K + 1`` bin edges of HL-Gauss's histogram; ``centers`` are the ``K`` values
the bins stand for (HL-Gauss's bin centres, Two-Hot's and C51's atoms), the ones the readouts
``value_from_logits(logits)`` and ``transform_from_probs(probs)`` average over. Two-Hot and
C51 have no ``edges``: their targets interpolate between neighbouring centres.

Each module owns one :class:`~hlgauss_torch.Support` (``loss.support``), built and validated
once. Its tensors are registered buffers, so ``.to(device)``, ``.double()`` and
``state_dict()`` treat them like any parameter; the numbers derived from the support (widths,
uniform spacing, HL-Gauss's window) come from the support value, so a loss call never reads a
device tensor back. Assigning ``loss.support = new_support`` (or ``loss.edges = t`` /
``loss.centers = t``, which build one) re-registers the buffers on the module's device, and
everything derived follows. ``load_state_dict`` rebuilds the support from the loaded buffers:
a state dict with another number of bins loads into a loss built with any. No constructor
draws random numbers; computation is in at least float32 whatever the logits' dtype.

Under ``with torch.device("meta"):`` the losses build their buffers on the meta device (the
support value stays on the CPU); ``to_empty()`` followed by ``load_state_dict()`` then gives a
working loss, as for any module's buffers.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import Tensor

from . import functional as F
from ._validation import (
    NAN_POLICIES,
    OUT_OF_RANGE,
    REDUCTIONS,
    NanPolicy,
    OutOfRange,
    Reduction,
    check_choice,
)
from .support import Support, SupportKind, SupportLike, SupportModule, check_real, check_sigma

__all__ = ["C51Loss", "CategoricalProjection", "HLGaussLoss", "TwoHotLoss"]


def _build_support(
    min_value: float | None,
    max_value: float | None,
    num_bins: int | None,
    values: SupportLike | Support | None,
    kind: SupportKind,
) -> tuple[Support, torch.device]:
    """The support of a constructor's arguments, and the device of its buffers.

    ``values`` are explicit edges or centres (``kind``), or a :class:`Support` of that kind,
    passed instead of the range. The device is an explicit tensor's own, else the ambient
    default one (``with torch.device``).
    """
    if values is not None:
        if num_bins is not None or min_value is not None or max_value is not None:
            raise ValueError(f"pass either min_value, max_value and num_bins or {kind}=, not both")
        if isinstance(values, Support):
            if values.kind != kind:
                raise ValueError(
                    f"{kind}= needs a support of {kind}, got one of {values.kind}: build it with "
                    f"kind={kind!r}"
                )
            return values, torch.empty(()).device
        device = values.device if isinstance(values, Tensor) else torch.empty(()).device
        return Support(values, kind), device
    if min_value is None or max_value is None or num_bins is None:
        raise ValueError(f"min_value, max_value and num_bins are required (or {kind}=)")
    return Support.uniform(min_value, max_value, num_bins, kind=kind), torch.empty(()).device


class _CategoricalLoss(SupportModule):
    """A loss on a support: the reduction, the readouts and the support's bounds."""

    centers: Tensor
    _support_buffers: tuple[str, ...] = ("centers",)
    _support_kind: ClassVar[SupportKind | None] = "centers"

    def __init__(self, support: Support, device: torch.device, reduction: Reduction) -> None:
        super().__init__()
        self.reduction = reduction
        with torch.device(device):
            self.support = support

    @property
    def reduction(self) -> Reduction:
        """``"mean"``, ``"sum"`` or ``"none"``; checked when set."""
        return self._reduction

    @reduction.setter
    def reduction(self, value: Reduction) -> None:
        check_choice("reduction", value, REDUCTIONS)
        self._reduction: Reduction = value

    @property
    def num_bins(self) -> int:
        """Number of bins ``K`` (the logits' last dimension)."""
        return self._support.num_bins

    @property
    def min_value(self) -> float:
        """Lower end of the support, in value units."""
        return self._support.min_value

    @property
    def max_value(self) -> float:
        """Upper end of the support, in value units."""
        return self._support.max_value

    def transform_from_probs(self, probs: Tensor) -> Tensor:
        """Expected value ``sum_i p_i c_i`` of ``(*batch, K)`` probabilities -> ``(*batch)``."""
        return F.probs_to_value(probs, self.centers, support=self._support)

    def value_from_logits(self, logits: Tensor) -> Tensor:
        """Predicted value ``sum_i softmax(logits)_i c_i``: ``(*batch, K) -> (*batch)``."""
        return F.value_from_logits(logits, self.centers, support=self._support)

    def probs_from_logits(self, logits: Tensor) -> Tensor:
        """Predicted probabilities ``softmax(logits)``: ``(*batch, K) -> (*batch, K)``."""
        return F.probs_from_logits(logits, self.num_bins)

    def out_of_support_fraction(self, target: Tensor) -> Tensor:
        """Fraction of ``target`` outside the support, a 0-d tensor (no device sync)."""
        return F.out_of_support_fraction(target, self.min_value, self.max_value)

    def extra_repr(self) -> str:
        """The support and the reduction, as ``repr`` shows them."""
        return (
            f"min_value={self.min_value:g}, max_value={self.max_value:g}, "
            f"num_bins={self.num_bins}, reduction={self.reduction!r}"
        )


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
        sigma: Gaussian standard deviation; default ``sigma_ratio * bin_width``. In value units
            for uniform bins; for non-uniform ones, in the units of the support's uniform
            space (:attr:`~hlgauss_torch.Support.grid`: the transform's, or bins for edges
            without one), where the Gaussian is built (see below).
        sigma_ratio: ``sigma / bin_width`` when ``sigma`` is not given (default 0.75, the
            paper's Table 4; mass on about 6 bins). For non-uniform edges the width is the
            one in the uniform space (:attr:`~hlgauss_torch.Support.grid_width`).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        edges: Instead of the three range arguments, ``(K + 1,)`` strictly increasing edges,
            or a :class:`~hlgauss_torch.Support` of edges (e.g. :meth:`Support.from_transform
            <hlgauss_torch.Support.from_transform>`), which keeps its transform.
        out_of_range: ``"clip"`` (default): targets outside the support are clipped to its
            ends. ``"truncate"``: the paper's listing (Gaussian renormalised over the support),
            computed without its NaN.
        nan_policy: ``"raise"`` (default) or ``"ignore"`` (NaN targets are masked out).
        validate_args: ``False`` skips the NaN check, which costs one device sync per call.

    Every argument after ``num_bins`` is keyword-only.

    Attributes:
        support: The :class:`~hlgauss_torch.Support` (of edges); assign a new one to change it.
        edges: ``(K + 1,)`` bin edges (a buffer).
        centers: ``(K,)`` bin centres ``(e_i + e_{i+1}) / 2``, where the readouts put each
            bin's value (a buffer).

    Raises:
        ValueError: For a ``sigma`` (or ``sigma * bin_width``) that is not finite or is below
            :data:`~hlgauss_torch.support.SIGMA_MIN_RATIO` of the smallest bin width.

    Shape:
        - logits: ``(*batch, K)``; target: ``(*batch)`` or ``(*batch, 1)``.
        - output: scalar, or ``(*batch)`` with ``reduction="none"``.

    Values within about ``sigma`` of the ends are read out with a bias towards the inside
    (up to about 0.7 bins at the ends for ``sigma_ratio = 0.75``): widen the support with
    :func:`hlgauss_torch.support.padded_range` if such values matter.

    **Non-uniform edges.** The Gaussian is built in the support's uniform space: the target
    ``y`` moves to ``u = f(y)`` (``f``: the support's transform, e.g. symlog for
    :meth:`symexp`, or the piecewise-linear map through the edges), the edges to the
    uniform grid ``u_i = f(e_i)`` and ``sigma`` is in that space's units, so that the
    target's mass lies on about six bins wherever ``y`` is (see
    :func:`hlgauss_torch.functional.hl_gauss_loss` for the maths). The readout stays
    ``sum_i p_i c_i`` at the bin centres in value units, which is not the target's own value
    there: a Gaussian in symlog space has a mean in value units further from 0 than its
    centre (Jensen), so on symlog bins (``sigma_ratio = 0.75``) the readout of a target is
    about 1 % of ``1 + |y|`` (0.08 of its bin's width) too large in magnitude, away from the
    ends. :meth:`TwoHotLoss.symexp` reads its targets out exactly.

    ``sigma`` is saved in ``state_dict`` (as extra state) with the edges, and restored by
    ``load_state_dict``. Assigning a new support keeps ``sigma`` in value units.

    Examples:
        >>> import torch
        >>> loss_fn = HLGaussLoss(min_value=-10.0, max_value=10.0, num_bins=51)
        >>> logits = torch.randn(32, 51, requires_grad=True)
        >>> loss = loss_fn(logits, torch.randn(32))
        >>> loss.backward()
        >>> loss_fn.value_from_logits(logits).shape
        torch.Size([32])
        >>> y = torch.tensor([1.5])
        >>> torch.allclose(loss_fn.transform_from_probs(loss_fn.transform_to_probs(y)), y)
        True
    """

    edges: Tensor
    _support_buffers = ("edges", "centers")
    _support_kind: ClassVar[SupportKind | None] = "edges"

    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        *,
        sigma: float | None = None,
        sigma_ratio: float = 0.75,
        reduction: Reduction = "mean",
        edges: SupportLike | Support | None = None,
        out_of_range: OutOfRange = "clip",
        nan_policy: NanPolicy = "raise",
        validate_args: bool = True,
    ) -> None:
        support, device = _build_support(min_value, max_value, num_bins, edges, "edges")
        if sigma is None:
            width = support.grid_width
            check_sigma(sigma_ratio, _sigma_min_width(support), "sigma_ratio", scale=width)
            sigma = sigma_ratio * width
        else:
            check_sigma(sigma, _sigma_min_width(support))
        self.__dict__["_sigma"] = float(sigma)
        self.out_of_range = out_of_range
        self.nan_policy = nan_policy
        self.validate_args = validate_args
        super().__init__(support, device, reduction)

    @classmethod
    def symexp(
        cls,
        num_bins: int = 255,
        *,
        low: float = -20.0,
        high: float = 20.0,
        sigma_ratio: float = 0.75,
        **kwargs: Any,
    ) -> HLGaussLoss:
        """HL-Gauss on edges uniform in symlog space, for values of unknown scale.

        The edges are :meth:`Support.symexp(num_bins, low=low, high=high, kind="edges")
        <hlgauss_torch.Support.symexp>` (``symexp(linspace(low, high, K + 1))``: bins about
        ``0.16 (1 + |y|)`` wide for the defaults, over ``+-4.85e8``) and the Gaussian is
        built in symlog space with ``sigma = sigma_ratio`` symlog-space bins, so every
        target's mass lies on about six bins. Other keyword arguments are the constructor's.
        :class:`~hlgauss_torch.CategoricalHead` zero-initialises its output layer on this
        support, so the first prediction is exactly 0.

        Args:
            num_bins: Number of bins ``K >= 2`` (default 255).
            low: Lower end in symlog units (default -20).
            high: Upper end in symlog units (default 20).
            sigma_ratio: ``sigma`` in symlog-space bin widths (default 0.75).
            **kwargs: ``reduction``, ``out_of_range``, ``nan_policy``, ``validate_args``.

        References:
            Hafner et al. 2023, "Mastering Diverse Domains through World Models",
            arXiv 2301.04104 (symlog, symexp-spaced bins).

        Examples:
            >>> import torch
            >>> loss_fn = HLGaussLoss.symexp(255)
            >>> p = loss_fn.transform_to_probs(torch.tensor([0.0, 1e3, -1e6]))
            >>> (p.topk(6).values.sum(-1) > 0.99).tolist()
            [True, True, True]
        """
        support = Support.symexp(num_bins, low=low, high=high, kind="edges")
        return cls(edges=support, sigma_ratio=sigma_ratio, **kwargs)

    def _check_support(self, support: Support) -> None:
        check_sigma(self._sigma, _sigma_min_width(support))

    @property
    def sigma(self) -> float:
        """The Gaussian's standard deviation, in the support's uniform space; checked when set.

        Value units for uniform bins; for non-uniform ones, the units of
        :attr:`~hlgauss_torch.Support.grid` (e.g. symlog units).
        """
        return float(self._sigma)

    @sigma.setter
    def sigma(self, value: float) -> None:
        check_sigma(value, _sigma_min_width(self._support))
        self._sigma = float(value)

    @property
    def sigma_ratio(self) -> float:
        """``sigma`` divided by the bin width (in the uniform space for non-uniform bins)."""
        return self.sigma / self._support.grid_width

    @property
    def out_of_range(self) -> OutOfRange:
        """``"clip"`` or ``"truncate"``; checked when set."""
        return self._out_of_range

    @out_of_range.setter
    def out_of_range(self, value: OutOfRange) -> None:
        check_choice("out_of_range", value, OUT_OF_RANGE)
        self._out_of_range: OutOfRange = value

    @property
    def nan_policy(self) -> NanPolicy:
        """``"raise"`` or ``"ignore"``; checked when set."""
        return self._nan_policy

    @nan_policy.setter
    def nan_policy(self, value: NanPolicy) -> None:
        check_choice("nan_policy", value, NAN_POLICIES)
        self._nan_policy: NanPolicy = value

    def get_extra_state(self) -> dict[str, Any]:
        """``sigma``, saved in ``state_dict``."""
        return {"sigma": self.sigma}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores ``sigma`` from ``state_dict``."""
        if not isinstance(state, dict) or "sigma" not in state:
            raise RuntimeError(
                f"HLGaussLoss.load_state_dict: the extra state {state!r} has no 'sigma': it was "
                "not saved by an HLGaussLoss"
            )
        check_real("sigma", state["sigma"])
        self.sigma = float(state["sigma"])

    def _load_support(self, state_dict: dict[str, Any], prefix: str, errors: list[str]) -> None:
        extra = state_dict.get(prefix + "_extra_state")
        if isinstance(extra, dict) and "sigma" in extra:  # the sigma the loaded edges go with
            self.__dict__["_sigma"] = float(extra["sigma"])
        super()._load_support(state_dict, prefix, errors)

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
            logits, target, self.edges, self._sigma, reduction=self._reduction, weight=weight,
            mask=mask, out_of_range=self._out_of_range, nan_policy=self._nan_policy,
            validate_args=self.validate_args, support=self._support,
        )  # fmt: skip

    def transform_to_probs(self, target: Tensor) -> Tensor:
        """HL-Gauss target distribution ``(*batch) -> (*batch, K)`` (paper Appendix A)."""
        return F.hl_gauss_probs(
            target, self.edges, self._sigma, out_of_range=self._out_of_range, support=self._support
        )

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return (
            f"min_value={self.min_value:g}, max_value={self.max_value:g}, "
            f"num_bins={self.num_bins}, sigma={self.sigma:.6g}, reduction={self.reduction!r}, "
            f"out_of_range={self.out_of_range!r}"
        )


def _sigma_min_width(support: Support) -> float:
    """The narrowest bin where HL-Gauss's Gaussian lives: in value units, or on the grid."""
    return support.min_width if support.grid is None else support.grid_width


class _AtomLoss(_CategoricalLoss):
    """The constructor Two-Hot and C51 share: atoms from a range, or explicit ``centers``."""

    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        *,
        reduction: Reduction = "mean",
        centers: SupportLike | Support | None = None,
        nan_policy: NanPolicy = "raise",
        validate_args: bool = True,
    ) -> None:
        support, device = _build_support(min_value, max_value, num_bins, centers, "centers")
        self.nan_policy = nan_policy
        self.validate_args = validate_args
        super().__init__(support, device, reduction)

    @property
    def nan_policy(self) -> NanPolicy:
        """``"raise"`` or ``"ignore"`` for NaN targets; checked when set."""
        return self._nan_policy

    @nan_policy.setter
    def nan_policy(self, value: NanPolicy) -> None:
        check_choice("nan_policy", value, NAN_POLICIES)
        self._nan_policy: NanPolicy = value

    def transform_to_probs(self, target: Tensor) -> Tensor:
        """Two-Hot distribution of ``target`` on the centres: ``(*batch) -> (*batch, K)``."""
        return F.two_hot_probs(target, self.centers)


class TwoHotLoss(_AtomLoss):
    """Two-Hot cross-entropy (paper §3.1; Schrittwieser et al. 2020, MuZero).

    ``K`` centres (atoms) ``z = linspace(min_value, max_value, K)``; a target between ``z_i``
    and ``z_{i+1}`` puts ``(z_{i+1} - y) / dz`` on ``z_i`` and ``(y - z_i) / dz`` on
    ``z_{i+1}``, so the distribution's mean is exactly ``y`` for every target in
    ``[min_value, max_value]``. Targets outside are clipped to the nearest end.

    Args:
        min_value, max_value, num_bins: The centres' range and count (``K >= 2``).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        centers: Instead of the range, ``(K,)`` strictly increasing centres.
        nan_policy, validate_args: As in :class:`HLGaussLoss`.

    Every argument after ``num_bins`` is keyword-only.

    Attributes:
        support: The :class:`~hlgauss_torch.Support` (of centres); assign a new one to change it.
        centers: ``(K,)`` centres, the atoms the targets and readouts use (a buffer). There
            are no ``edges``: the target interpolates between neighbouring centres.

    Examples:
        >>> import torch
        >>> loss_fn = TwoHotLoss(0.0, 100.0, 101)
        >>> loss_fn.transform_from_probs(loss_fn.transform_to_probs(torch.tensor([42.42])))
        tensor([42.4200])
    """

    @classmethod
    def symexp(
        cls, num_bins: int = 255, *, low: float = -20.0, high: float = 20.0, **kwargs: Any
    ) -> TwoHotLoss:
        """DreamerV3's value and reward loss: Two-Hot on symexp-spaced atoms.

        The atoms are :meth:`Support.symexp(num_bins, low=low, high=high)
        <hlgauss_torch.Support.symexp>`, ``symexp(linspace(low, high, K))`` (255 atoms over
        ``+-4.85e8`` by default), so no range has to be chosen for values of unknown scale.
        The Two-Hot target is built on the atoms in value units (its mean is exactly the
        clipped target) and the readout sums in mirrored pairs, so zero logits read out
        exactly 0. A :class:`~hlgauss_torch.CategoricalHead` on this support (``for_loss``)
        zero-initialises its output layer, as DreamerV3 does.

        Args:
            num_bins: Number of atoms ``K >= 2`` (default 255).
            low: Lower end in symlog units (default -20).
            high: Upper end in symlog units (default 20).
            **kwargs: ``reduction``, ``nan_policy``, ``validate_args``.

        References:
            Hafner et al. 2023, "Mastering Diverse Domains through World Models",
            arXiv 2301.04104 (symexp Two-Hot, zero-initialised output layer).

        Examples:
            >>> import torch
            >>> loss_fn = TwoHotLoss.symexp()
            >>> loss_fn.value_from_logits(torch.zeros(255)).item()
            0.0
            >>> loss_fn.transform_from_probs(loss_fn.transform_to_probs(torch.tensor([1e4])))
            tensor([10000.])
        """
        return cls(centers=Support.symexp(num_bins, low=low, high=high), **kwargs)

    def forward(
        self,
        logits: Tensor,
        target: Tensor,
        weight: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Cross-entropy of ``logits (*batch, K)`` against the Two-Hot targets of ``target``."""
        return F.two_hot_loss(
            logits, target, self.centers, reduction=self._reduction, weight=weight, mask=mask,
            nan_policy=self._nan_policy, validate_args=self.validate_args, support=self._support,
        )  # fmt: skip


class C51Loss(_AtomLoss):
    """Cross-entropy against a categorical target distribution, as in C51 (paper §3.2).

    Build the target with :meth:`project` (or :class:`CategoricalProjection`) from the target
    network's next-state probabilities, then call the loss with it.

    Args:
        min_value, max_value, num_bins: Centres (atoms) ``linspace(min_value, max_value, K)``.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        centers: Instead of the range, ``(K,)`` strictly increasing centres.
        nan_policy, validate_args: As in :class:`TwoHotLoss`, for :meth:`transform_to_probs`'s
            callers; the loss itself takes probabilities.

    Every argument after ``num_bins`` is keyword-only.

    Attributes:
        support: The :class:`~hlgauss_torch.Support` (of centres); assign a new one to change it.
        centers: ``(K,)`` centres (atoms) of the distributions (a buffer). There are no
            ``edges``: the projection interpolates between neighbouring centres.

    Shape:
        ``forward(logits (*batch, K), target_probs (*batch, K))``.

    Examples:
        >>> import torch
        >>> loss_fn = C51Loss(-10.0, 10.0, 51)
        >>> next_probs = torch.softmax(torch.randn(4, 51), -1)
        >>> target = loss_fn.project(next_probs, torch.ones(4), 0.99, torch.zeros(4))
        >>> loss = loss_fn(torch.randn(4, 51, requires_grad=True), target)
    """

    def forward(
        self,
        logits: Tensor,
        target_probs: Tensor,
        weight: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Cross-entropy of ``logits (*batch, K)`` against ``target_probs (*batch, K)``."""
        return F.cross_entropy_with_probs(
            logits, target_probs, reduction=self._reduction, weight=weight, mask=mask
        )

    def project(
        self, next_probs: Tensor, rewards: Tensor, discounts: Tensor | float, dones: Tensor
    ) -> Tensor:
        """C51 target distribution; see :func:`hlgauss_torch.functional.categorical_projection`."""
        return F.categorical_projection(next_probs, rewards, discounts, dones, self.centers)


class CategoricalProjection(SupportModule):
    """C51's categorical projection of the distributional Bellman target (paper §3.2, eq. 3.4).

    Args:
        min_value, max_value, num_bins: Centres (atoms) ``linspace(min_value, max_value, K)``.
        centers: Instead of the range, ``(K,)`` strictly increasing centres.

    Every argument after ``num_bins`` is keyword-only.

    Attributes:
        support: The :class:`~hlgauss_torch.Support` (of centres).
        centers: ``(K,)`` centres (atoms) the distributions live on (a buffer); no ``edges``,
            as for :class:`C51Loss`.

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

    centers: Tensor
    _support_buffers = ("centers",)
    _support_kind: ClassVar[SupportKind | None] = "centers"

    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        *,
        centers: SupportLike | None = None,
    ) -> None:
        super().__init__()
        support, device = _build_support(min_value, max_value, num_bins, centers, "centers")
        with torch.device(device):
            self.support = support

    @property
    def num_bins(self) -> int:
        """Number of centres ``K``."""
        return self._support.num_bins

    def forward(
        self, next_probs: Tensor, rewards: Tensor, discounts: Tensor | float, dones: Tensor
    ) -> Tensor:
        """Projects ``rewards + discounts * (1 - dones) * Z'`` onto the centres."""
        return F.categorical_projection(next_probs, rewards, discounts, dones, self.centers)

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        s = self._support
        return f"min_value={s.min_value:g}, max_value={s.max_value:g}, num_bins={s.num_bins}"
