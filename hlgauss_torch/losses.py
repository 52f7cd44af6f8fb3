"""``nn.Module`` losses: thin wrappers that hold the support and call :mod:`.functional`.

``loss = HLGaussLoss(min_value, max_value, num_bins)(logits, target)`` replaces
``loss = F.mse_loss(pred, target)``: the model outputs ``K`` logits instead of one number, and
:meth:`HLGaussLoss.value_from_logits` reads the prediction back out.

The words are the same on every loss, the projection and :class:`~hlgauss_torch.CategoricalHead`:
``edges`` are the ``K + 1`` bin edges of HL-Gauss's histogram; ``centers`` are the ``K`` values
the bins stand for (HL-Gauss's bin centres, Two-Hot's and C51's atoms), the ones the readouts
``value_from_logits(logits)`` and ``transform_from_probs(probs)`` average over. Two-Hot and
C51 have no ``edges``: their targets interpolate between neighbouring centres, and no
formula of theirs uses a bin's boundaries.

Every constant (edges, centres) is a registered buffer, so ``.to(device)``, ``.double()`` and
``state_dict()`` treat it like any parameter; no constructor draws random numbers.
Computation is in at least float32 whatever the logits' dtype. State dicts saved under the
buffers' earlier names (``support``, ``atoms``) load.

The numbers derived from the bins (widths, HL-Gauss's window, the spacing of uniform bins) are
kept as Python numbers so that a loss call never reads a device tensor back. They are
recomputed, together with HL-Gauss's centres, whenever the defining buffer (``edges`` for
HL-Gauss, ``centers`` otherwise) changes: after ``load_state_dict``, after an in-place edit
(``loss.edges.mul_(2)``, tracked by the tensor's version counter) and after
``loss.edges = other``. Edits that bypass the version counter (through ``.data`` or a NumPy
view) are not seen; assign a new tensor instead.

Under ``with torch.device("meta"):`` the losses build their buffers on the meta device (the
derived numbers come from the constructor's arguments); ``to_empty()`` followed by
``load_state_dict()`` then gives a working loss, as for any module's buffers.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor

from . import _cross_entropy, _deprecation, _targets
from . import functional as F
from ._validation import (
    NAN_POLICIES,
    OUT_OF_RANGE,
    REDUCTIONS,
    check_bins,
    check_choice,
    compute_dtype,
    window_size,
)
from .functional import NanPolicy, OutOfRange, Reduction
from .support import (
    SupportModule,
    bin_centers,
    check_range,
    check_real,
    check_sigma,
    uniform_centers,
    uniform_edges,
    validate_support,
)

__all__ = ["C51Loss", "CategoricalProjection", "HLGaussLoss", "TwoHotLoss"]

SupportLike = Tensor | Sequence[float]

#: what each constructor's explicit bins are: ``(argument, description, fewest entries)``
_BIN_ARGUMENTS = {"edges": ("edges", "bin edges", 3), "centers": ("centers", "bin centres", 2)}


def _resolve_support(
    min_value: float | None,
    max_value: float | None,
    num_bins: int | None,
    bins: SupportLike | None,
    make: Callable[[float, float, int], Tensor],
    arg: str,
) -> tuple[Tensor, torch.device]:
    """Builds uniform bins or checks explicit ones; returns them and their buffer's device.

    ``arg`` names the constructor argument that passes explicit bins (``"edges"`` or
    ``"centers"``). The values are built and checked on the CPU (an explicit tensor where it
    is), so that construction works under ``with torch.device("meta")``; the device returned
    is the ambient default one, or an explicit tensor's own.
    """
    arg, kind, min_size = _BIN_ARGUMENTS[arg]
    device = torch.empty(()).device  # honours `with torch.device(...)` and set_default_device
    with torch.device("cpu"):
        if bins is not None:
            if num_bins is not None or min_value is not None or max_value is not None:
                raise ValueError(
                    f"pass either min_value, max_value and num_bins or {arg}= ({kind}), not both"
                )
            if isinstance(bins, Tensor):
                device = bins.device
            return validate_support(bins, arg, min_size=min_size), device
        if min_value is None or max_value is None or num_bins is None:
            raise ValueError(
                f"min_value, max_value and num_bins are required (or {arg}= a 1-D tensor of {kind})"
            )
        check_range(min_value, max_value, num_bins)
        out = make(float(min_value), float(max_value), int(num_bins))
    if not bool((out[1:] > out[:-1]).all()):
        raise ValueError(
            f"[{min_value}, {max_value}] is too narrow for {out.numel()} distinct {kind} in "
            f"{out.dtype}: adjacent {kind} round to the same number; use fewer bins or a wider "
            f"range"
        )
    return out, device


def _refresh_after_load(module: _CategoricalLoss, incompatible_keys: Any) -> None:
    module._refresh()


def _host_values(bins: Tensor, name: str) -> Tensor:
    """``bins`` as float64 on the CPU (one device read), checked to be usable."""
    values = bins.detach().to("cpu", torch.float64)
    widths = values[1:] - values[:-1]
    if not (bool(torch.isfinite(values).all()) and bool((widths > 0).all())):
        raise ValueError(
            f"{name} must be finite and strictly increasing; it was changed (in place, by "
            "assignment, or left uninitialised by to_empty() without a load_state_dict())"
        )
    return values


def _uniform_spacing(values: Tensor, dtype: torch.dtype) -> tuple[float, float] | None:
    """``(origin, spacing)`` when ``values`` are ``linspace`` to ``dtype``'s rounding, else None.

    Uniform supports take the arithmetic bin lookup; it only needs to be right to within
    rounding, which the kernels and the windowed targets allow for.
    """
    lo, hi, n = float(values[0]), float(values[-1]), values.numel()
    ref = torch.linspace(lo, hi, n, dtype=torch.float64, device="cpu")
    eps = torch.finfo(dtype).eps if dtype.is_floating_point else 0.0
    tol = 4.0 * max(eps, torch.finfo(torch.float64).eps) * max(abs(lo), abs(hi))
    if float((values - ref).abs().max()) > tol:
        return None
    return lo, (hi - lo) / (n - 1)


#: the ``kind`` recorded in each loss's extra state, to name a mismatch on load
_KINDS = {"HLGaussLoss": "hl_gauss", "TwoHotLoss": "two_hot"}


def _check_extra_state(module: _CategoricalLoss, state: Any, required: tuple[str, ...]) -> None:
    """Raises a ``RuntimeError`` naming the mismatch when ``state`` is not ``module``'s kind."""
    own = module._kind
    name = type(module).__name__
    saved = state.get("kind") if isinstance(state, dict) else None
    if saved is None and isinstance(state, dict):  # saved before the kind was recorded
        saved = "hl_gauss" if "sigma" in state else own if "uniform" in state else None
    if saved != own or not all(key in state for key in required):
        keys = sorted(state) if isinstance(state, dict) else type(state).__name__
        origin = {v: k for k, v in _KINDS.items()}.get(str(saved), "another module")
        raise RuntimeError(
            f"{name}.load_state_dict: this state_dict was saved by {origin} (extra state "
            f"{keys}), not by {name}; {name} needs {list(required) or 'no extra keys'} in its "
            f"extra state. Load it into a {origin}, or build the loss you need and load only "
            f"the buffers with strict=False"
        )


class _CategoricalLoss(SupportModule):
    """Shared readouts, buffers and validation for the categorical losses.

    ``_support_name`` names the buffer that defines the bins (``"edges"`` for HL-Gauss,
    ``"centers"`` for Two-Hot and C51). Python numbers derived from it (its ends, and what
    subclasses add in :meth:`_derive`) are cached and tied to the buffer they came from and its
    version counter: :meth:`_fresh` recomputes them, and HL-Gauss's centres, when that buffer
    was replaced or edited in place. Device moves keep them; ``load_state_dict`` recomputes
    them.
    """

    centers: Tensor
    _support_name = "centers"
    _support_buffers: tuple[str, ...] = ("centers",)
    _kind = ""

    def __init__(self, reduction: Reduction) -> None:
        super().__init__()
        self.reduction = reduction
        self._lo = self._hi = 0.0
        self._cached_support: Tensor | None = None
        self._cached_version = -1
        self.register_load_state_dict_post_hook(_refresh_after_load)

    @property
    def reduction(self) -> Reduction:
        """``"mean"``, ``"sum"`` or ``"none"``; checked when set, so ``forward`` need not."""
        return self._reduction

    @reduction.setter
    def reduction(self, value: Reduction) -> None:
        check_choice("reduction", value, REDUCTIONS)
        self._reduction: Reduction = value

    @property
    def nan_policy(self) -> NanPolicy:
        """``"raise"`` or ``"ignore"``; checked when set."""
        return self._nan_policy

    @nan_policy.setter
    def nan_policy(self, value: NanPolicy) -> None:
        check_choice("nan_policy", value, NAN_POLICIES)
        self._nan_policy: NanPolicy = value

    def _bins(self) -> Tensor:
        """The buffer that defines the bins (``edges`` or ``centers``)."""
        bins: Tensor = getattr(self, self._support_name)
        return bins

    def _register(self, bins: Tensor, device: torch.device) -> None:
        """Derives the cached numbers from ``bins`` (on the CPU), then registers the buffers."""
        self._derive(_host_values(bins, self._support_name), bins.dtype)
        self.register_buffer(self._support_name, bins.to(device))
        centers = self._centers_of(bins)
        if centers is not None:
            self.register_buffer("centers", centers.to(device))
        self._mark_fresh()

    def _derive(self, values: Tensor, dtype: torch.dtype) -> None:
        """Sets the cached numbers from the bins' float64 CPU ``values``."""
        self._lo, self._hi = float(values[0]), float(values[-1])

    def _centers_of(self, bins: Tensor) -> Tensor | None:
        """The centres that ``bins`` imply, or None when ``bins`` are the centres."""
        return None

    def _mark_fresh(self) -> None:
        bins = self._bins()
        self._cached_support = bins
        self._cached_version = bins._version

    def _refresh(self) -> None:
        """Recomputes the cached numbers from the bins (after ``load_state_dict``)."""
        bins = self._bins()
        if bins.device.type == "meta":  # no values to read: keep the numbers
            return
        self._derive(_host_values(bins, self._support_name), bins.dtype)
        self._mark_fresh()

    def _fresh(self) -> Tensor:
        """The bins, after recomputing the cache and the centres if they changed since.

        Skipped while ``torch.compile`` traces (the compiled code holds the numbers it saw).
        """
        bins = self._bins()
        if torch.compiler.is_compiling() or (
            bins is self._cached_support and bins._version == self._cached_version
        ):
            return bins
        self._refresh()
        centers = self._centers_of(bins)
        if centers is not None:
            with torch.no_grad():
                if self.centers.shape == centers.shape:
                    self.centers.copy_(centers.to(self.centers.dtype))
                else:
                    self.centers = centers
        return bins

    def _apply(self, fn: Any, recurse: bool = True) -> Any:
        old = self._buffers.get(self._support_name)
        was_fresh = (
            old is not None
            and old is self._cached_support
            and old._version == self._cached_version
            and old.device.type != "meta"
        )
        out = super()._apply(fn, recurse)
        new = self._buffers.get(self._support_name)
        if was_fresh and new is not None and old is not None:
            if new.dtype != old.dtype:  # the values may round: derive them from the old buffer
                coarser = max(old.dtype, new.dtype, key=lambda d: torch.finfo(d).eps)
                self._derive(_host_values(old.to(new.dtype), self._support_name), coarser)
            self._mark_fresh()
        return out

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
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        # PyTorch reports a missing extra state only when strict; report it either way, like
        # any missing buffer (the module keeps its own value, e.g. its sigma)
        key = prefix + "_extra_state"
        has_extra = type(self).set_extra_state is not torch.nn.Module.set_extra_state
        if has_extra and not strict and key not in state_dict and key not in missing_keys:
            missing_keys.append(key)

    @property
    def num_bins(self) -> int:
        """Number of bins ``K`` (the logits' last dimension)."""
        return int(self.centers.numel())

    @property
    def min_value(self) -> float:
        """Lower end of the support, in value units."""
        self._fresh()
        return self._lo

    @property
    def max_value(self) -> float:
        """Upper end of the support, in value units."""
        self._fresh()
        return self._hi

    def transform_from_probs(self, probs: Tensor) -> Tensor:
        """Expected value ``sum_i p_i c_i`` of ``(*batch, K)`` probabilities -> ``(*batch)``."""
        self._fresh()
        return F.probs_to_value(probs, self.centers)

    def value_from_logits(self, logits: Tensor) -> Tensor:
        """Predicted value ``sum_i softmax(logits)_i c_i``: ``(*batch, K) -> (*batch)``."""
        self._fresh()
        return F.expected_value(logits, self.centers)

    def probs_from_logits(self, logits: Tensor) -> Tensor:
        """Predicted probabilities ``softmax(logits)`` in at least float32: ``(*batch, K)``."""
        check_bins(logits, self.num_bins)
        return torch.softmax(logits.to(compute_dtype(logits.dtype)), -1)

    def value(self, logits: Tensor) -> Tensor:
        """Deprecated spelling of :meth:`value_from_logits`."""
        _deprecation.warn(f"{type(self).__name__}.value(logits)", "value_from_logits(logits)")
        return self.value_from_logits(logits)

    def out_of_support_fraction(self, target: Tensor) -> Tensor:
        """Fraction of ``target`` outside the support, a 0-d tensor (no device sync)."""
        bins = self._bins()
        return F.out_of_support_fraction(target, bins[0], bins[-1])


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
        edges: Instead of the three range arguments, ``(K + 1,)`` strictly increasing edges.
        out_of_range: ``"clip"`` (default): targets outside the support are clipped to its
            ends. ``"truncate"``: the paper's listing (Gaussian renormalised over the support),
            computed without its NaN.
        nan_policy: ``"raise"`` (default) or ``"ignore"`` (NaN targets are masked out).
        validate_args: ``False`` skips the NaN check, which costs one device sync per call.

    Every argument after ``num_bins`` is keyword-only.

    Attributes:
        edges: ``(K + 1,)`` bin edges (a buffer).
        centers: ``(K,)`` bin centres ``(e_i + e_{i+1}) / 2``, where the readouts put each
            bin's value (a buffer, recomputed from ``edges``).

    Raises:
        ValueError: For a ``sigma`` (or ``sigma * bin_width``) that is not finite or is below
            :data:`~hlgauss_torch.support.SIGMA_MIN_RATIO` of the smallest bin width.
        TypeError: For a string where ``sigma`` goes (a reduction is passed as
            ``reduction=``).

    Shape:
        - logits: ``(*batch, K)``; target: ``(*batch)`` or ``(*batch, 1)``.
        - output: scalar, or ``(*batch)`` with ``reduction="none"``.

    Values within about ``sigma`` of the ends are read out with a bias towards the inside
    (up to about 0.7 bins at the ends for ``sigma_ratio = 0.75``): widen the support with
    :func:`hlgauss_torch.support.padded_range` if such values matter.

    ``sigma`` is saved in ``state_dict`` (as extra state) and restored by ``load_state_dict``.
    Loading with ``strict=False`` a state dict without it (only the buffers) keeps this
    module's ``sigma`` in value units and lists ``"_extra_state"`` in the returned
    ``missing_keys``, as for any missing entry. A Two-Hot state dict is refused with an error
    that says so.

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
    _support_name = "edges"
    _support_buffers = ("edges", "centers")
    _renamed_buffers: ClassVar[Mapping[str, str]] = {"support": "edges"}
    _kind = "hl_gauss"
    support = _deprecation.Alias("edges")

    @_deprecation.legacy_arguments(
        positional=4,
        legacy=("sigma", "sigma_ratio", "reduction"),
        renamed={"support": "edges"},
        refuse_strings={"sigma": "reduction"},
    )
    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        *,
        sigma: float | None = None,
        sigma_ratio: float = 0.75,
        reduction: Reduction = "mean",
        edges: SupportLike | None = None,
        out_of_range: OutOfRange = "clip",
        nan_policy: NanPolicy = "raise",
        validate_args: bool = True,
    ) -> None:
        super().__init__(reduction)
        check_choice("out_of_range", out_of_range, OUT_OF_RANGE)
        check_choice("nan_policy", nan_policy, NAN_POLICIES)
        bins, device = _resolve_support(
            min_value, max_value, num_bins, edges, uniform_edges, "edges"
        )
        values = _host_values(bins, "edges")
        mean_width = float(values[-1] - values[0]) / (values.numel() - 1)
        min_width = float((values[1:] - values[:-1]).min())
        if sigma is None:
            check_sigma(sigma_ratio, min_width, "sigma_ratio", scale=mean_width)
            sigma = sigma_ratio * mean_width
        else:
            check_sigma(sigma, min_width)
        self._sigma = float(sigma)
        self.out_of_range = out_of_range
        self.nan_policy = nan_policy
        self.validate_args = validate_args
        self._register(bins, device)

    @property
    def sigma(self) -> float:
        """The Gaussian's standard deviation in value units; checked and re-derived when set."""
        return self._sigma

    @sigma.setter
    def sigma(self, value: float) -> None:
        check_sigma(value, self._min_width)
        self._sigma = float(value)
        self._window = window_size(self._sigma, self._min_width, self.num_bins)

    @property
    def out_of_range(self) -> OutOfRange:
        """``"clip"`` or ``"truncate"``; checked when set."""
        return self._out_of_range

    @out_of_range.setter
    def out_of_range(self, value: OutOfRange) -> None:
        check_choice("out_of_range", value, OUT_OF_RANGE)
        self._out_of_range: OutOfRange = value

    def _derive(self, values: Tensor, dtype: torch.dtype) -> None:
        """Ends, smallest width, window size and uniform spacing from the edges and sigma."""
        super()._derive(values, dtype)
        self._min_width = float((values[1:] - values[:-1]).min())
        check_sigma(self._sigma, self._min_width)
        self._window = window_size(self._sigma, self._min_width, values.numel() - 1)
        # uniform edges (to rounding) take the arithmetic bin lookup
        self._uniform = _uniform_spacing(values, dtype)

    def _centers_of(self, bins: Tensor) -> Tensor:
        return bin_centers(bins.detach())

    def get_extra_state(self) -> dict[str, Any]:
        """``sigma``, the loss's kind and whether the edges are uniform, for ``state_dict``."""
        return {"sigma": self.sigma, "uniform": self._uniform is not None, "kind": self._kind}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Restores ``sigma`` (the cache is refreshed afterwards); refuses another loss's state."""
        _check_extra_state(self, state, ("sigma",))
        check_real("sigma", state["sigma"])
        self._sigma = float(state["sigma"])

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
        edges = self._fresh()
        return _cross_entropy.hl_gauss_loss(
            logits,
            target,
            edges,
            self.sigma,
            self.reduction,
            weight,
            mask,
            self.out_of_range,
            self.nan_policy,
            self.validate_args,
            window=self._window,
            min_width=self._min_width,
            uniform=self._uniform,
        )

    def transform_to_probs(self, target: Tensor) -> Tensor:
        """HL-Gauss target distribution ``(*batch) -> (*batch, K)`` (paper Appendix A)."""
        edges = self._fresh()
        return _targets.hl_gauss_probs(
            target, edges, self.sigma, self.out_of_range, self._min_width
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
        centers: ``(K,)`` centres, the atoms the targets and readouts use (a buffer). There
            are no ``edges``: the target interpolates between neighbouring centres, and no
            bin boundary enters the maths.

    Examples:
        >>> import torch
        >>> loss_fn = TwoHotLoss(0.0, 100.0, 101)
        >>> loss_fn.transform_from_probs(loss_fn.transform_to_probs(torch.tensor([42.42])))
        tensor([42.4200])
    """

    _renamed_buffers: ClassVar[Mapping[str, str]] = {"support": "centers"}
    _kind = "two_hot"
    support = _deprecation.Alias("centers")

    @_deprecation.legacy_arguments(
        positional=4, legacy=("reduction",), renamed={"support": "centers"}
    )
    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        *,
        reduction: Reduction = "mean",
        centers: SupportLike | None = None,
        nan_policy: NanPolicy = "raise",
        validate_args: bool = True,
    ) -> None:
        super().__init__(reduction)
        check_choice("nan_policy", nan_policy, NAN_POLICIES)
        bins, device = _resolve_support(
            min_value, max_value, num_bins, centers, uniform_centers, "centers"
        )
        self.nan_policy = nan_policy
        self.validate_args = validate_args
        self._register(bins, device)

    def _derive(self, values: Tensor, dtype: torch.dtype) -> None:
        """Ends and uniform spacing (uniform centres, to rounding, take the fast path)."""
        super()._derive(values, dtype)
        self._uniform = _uniform_spacing(values, dtype)

    def get_extra_state(self) -> dict[str, Any]:
        """The loss's kind and whether the centres are uniform, saved in ``state_dict``."""
        return {"uniform": self._uniform is not None, "kind": self._kind}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        """Checks that ``state`` is a Two-Hot loss's (the cache is refreshed afterwards)."""
        _check_extra_state(self, state, ())

    def forward(
        self,
        logits: Tensor,
        target: Tensor,
        weight: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Cross-entropy of ``logits (*batch, K)`` against the Two-Hot targets of ``target``."""
        centers = self._fresh()
        return _cross_entropy.two_hot_loss(
            logits,
            target,
            centers,
            self.reduction,
            weight,
            mask,
            self.nan_policy,
            self.validate_args,
            uniform=self._uniform,
        )

    def transform_to_probs(self, target: Tensor) -> Tensor:
        """Two-Hot distribution ``(*batch) -> (*batch, K)``."""
        return F.two_hot_probs(target, self.centers)

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return (
            f"min_value={self.min_value:g}, max_value={self.max_value:g}, "
            f"num_bins={self.num_bins}, reduction={self.reduction!r}"
        )


class CategoricalProjection(SupportModule):
    """C51's categorical projection of the distributional Bellman target (paper §3.2, eq. 3.4).

    Args:
        min_value, max_value, num_bins: Centres (atoms) ``linspace(min_value, max_value, K)``.
        centers: Instead of the range, ``(K,)`` strictly increasing centres.

    Every argument after ``num_bins`` is keyword-only.

    Attributes:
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
    _renamed_buffers: ClassVar[Mapping[str, str]] = {"atoms": "centers"}
    atoms = _deprecation.Alias("centers")

    @_deprecation.legacy_arguments(renamed={"support": "centers"})
    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        *,
        centers: SupportLike | None = None,
    ) -> None:
        super().__init__()
        bins, device = _resolve_support(
            min_value, max_value, num_bins, centers, uniform_centers, "centers"
        )
        self.register_buffer("centers", bins.to(device))

    @property
    def num_bins(self) -> int:
        """Number of centres ``K``."""
        return int(self.centers.numel())

    def forward(
        self, next_probs: Tensor, rewards: Tensor, discounts: Tensor | float, dones: Tensor
    ) -> Tensor:
        """Projects ``rewards + discounts * (1 - dones) * Z'`` onto the centres."""
        return F.categorical_projection(next_probs, rewards, discounts, dones, self.centers)

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return (
            f"min_value={float(self.centers[0]):g}, max_value={float(self.centers[-1]):g}, "
            f"num_bins={self.num_bins}"
            if self.centers.device.type != "meta"
            else f"num_bins={self.num_bins}, device='meta'"
        )


class C51Loss(_CategoricalLoss):
    """Cross-entropy against a categorical target distribution, as in C51 (paper §3.2).

    Build the target with :meth:`project` (or :class:`CategoricalProjection`) from the target
    network's next-state probabilities, then call the loss with it.

    Args:
        min_value, max_value, num_bins: Centres (atoms) ``linspace(min_value, max_value, K)``.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        centers: Instead of the range, ``(K,)`` strictly increasing centres.

    Every argument after ``num_bins`` is keyword-only.

    Attributes:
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

    _renamed_buffers: ClassVar[Mapping[str, str]] = {"support": "centers"}
    support = _deprecation.Alias("centers")

    @_deprecation.legacy_arguments(
        positional=4, legacy=("reduction",), renamed={"support": "centers"}
    )
    def __init__(
        self,
        min_value: float | None = None,
        max_value: float | None = None,
        num_bins: int | None = None,
        *,
        reduction: Reduction = "mean",
        centers: SupportLike | None = None,
    ) -> None:
        super().__init__(reduction)
        bins, device = _resolve_support(
            min_value, max_value, num_bins, centers, uniform_centers, "centers"
        )
        self._register(bins, device)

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
        return F.categorical_projection(next_probs, rewards, discounts, dones, self.centers)

    def transform_to_probs(self, target: Tensor) -> Tensor:
        """Projection of a point mass at ``target`` onto the centres (Two-Hot): ``(*batch, K)``."""
        return F.two_hot_probs(target, self.centers)

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return (
            f"min_value={self.min_value:g}, max_value={self.max_value:g}, "
            f"num_bins={self.num_bins}, reduction={self.reduction!r}"
        )
