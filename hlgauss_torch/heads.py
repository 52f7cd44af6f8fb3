"""A categorical value head: features -> logits over bins, with readouts and a starting value."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import ClassVar

import torch
from torch import Tensor, nn

from . import functional as F
from .support import Support, SupportKind, SupportModule, validate_support

__all__ = ["CategoricalHead", "init_categorical_bias_"]


def _target_distribution(
    loss_or_centers: nn.Module | Tensor | Sequence[float],
) -> tuple[Tensor, Callable[[Tensor], Tensor], float, float]:
    """Centres, the ``value -> (*batch, K)`` target distribution and the support's ends."""
    if isinstance(loss_or_centers, nn.Module):
        loss = loss_or_centers
        centers = getattr(loss, "centers", None)
        to_probs = getattr(loss, "transform_to_probs", None)
        if not isinstance(centers, Tensor) or not callable(to_probs):
            raise TypeError(
                f"{type(loss).__name__} has no 'centers' buffer and 'transform_to_probs' "
                "method: pass a loss of this package or a 1-D tensor of bin centres"
            )
        support = getattr(loss, "support", None)
        if isinstance(support, Support):
            return centers, to_probs, support.min_value, support.max_value
        return centers, to_probs, float(centers[0]), float(centers[-1])
    centers = validate_support(loss_or_centers, "centers", min_size=2)
    return centers, lambda t: F.two_hot_probs(t, centers), float(centers[0]), float(centers[-1])


@torch.no_grad()
def init_categorical_bias_(
    layer: nn.Linear | Tensor,
    loss_or_centers: nn.Module | Tensor | Sequence[float],
    value: float | Sequence[float] | Tensor,
    *,
    n_outputs: int | None = None,
    min_prob: float = 1e-6,
) -> Tensor:
    """Sets the bias of a categorical head's last layer so that the head starts at ``value``.

    By default a categorical head starts near the middle of its support: PyTorch's
    initialisation makes the logits nearly equal, so the softmax is nearly uniform and the
    readout is about the mean of the bin centres (50 on ``(0, 100)``, where an MSE head starts
    near 0). This sets the bias, per output, to the log of the loss's target distribution
    ``p = loss.transform_to_probs`` (HL-Gauss: the Gaussian integrated over the bins; Two-Hot
    and C51: the two-hot pair; for a tensor of centres: the two-hot pair on them), with a
    floor ``eps = min_prob`` on every bin so that the logits stay finite::

        bias = log((1 - K eps) p(t) + eps),   t = (value - K eps mean(c)) / (1 - K eps)

    ``t`` corrects for the floor's mass, so ``softmax(bias)`` reads out ``value`` itself
    wherever the loss represents ``t`` exactly (Two-Hot and C51 between their end atoms,
    HL-Gauss more than about 4 sigma from the ends), and otherwise the loss's own readout of
    its target at ``value`` to within ``K eps (max_value - min_value)`` (HL-Gauss reads values
    within about 1 sigma of the ends inwards; see :func:`hlgauss_torch.support.padded_range`).
    The weights are left as they are, so the prediction at an input ``x`` also moves with
    ``W x``: typically by a fraction of a bin at PyTorch's default initialisation. Zero them
    too (``nn.init.zeros_(layer.weight)``) for exactly this start at every input.

    Args:
        layer: The last ``nn.Linear`` (its bias is set), or the bias itself: ``(n_outputs *
            K,)`` entries laid out as ``(n_outputs, K)``, the layout of ``.view(B, A, K)``.
        loss_or_centers: A loss of this package (its ``transform_to_probs`` gives the target
            distribution) or ``(K,)`` increasing bin centres / atoms (two-hot on them).
        value: The starting prediction: one number for every output, or ``(n_outputs,)``
            values (e.g. one per action). Must lie in the support: ``[min_value,
            max_value]`` of a loss, ``[centers[0], centers[-1]]`` for centres.
        n_outputs: Values predicted per input (default: the bias's size divided by ``K``);
            when given, it is checked against the bias.
        min_prob: The floor ``eps`` on each bin's probability, in ``(0, 1 / K)``. The default,
            1e-6, starts the bins far from ``value`` about 13 below its own logit.

    Returns:
        The bias, set in place (no gradient is recorded).

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from hlgauss_torch import HLGaussLoss
        >>> loss_fn = HLGaussLoss(0.0, 100.0, 51)
        >>> last = nn.Linear(64, 2 * 51)  # 2 actions x 51 bins
        >>> _ = init_categorical_bias_(last, loss_fn, 10.0)
        >>> logits = last(torch.zeros(1, 64)).view(1, 2, 51)
        >>> loss_fn.value_from_logits(logits).detach()
        tensor([[10.0000, 10.0000]])
    """
    bias = layer.bias if isinstance(layer, nn.Linear) else layer
    if not isinstance(bias, Tensor):
        raise ValueError(
            f"{type(layer).__name__} has no bias to set: build it with bias=True to start a "
            "categorical head at a chosen value"
        )
    if bias.device.type == "meta":  # no values to write; call it again after ``to_empty``
        return bias
    centers, to_probs, lo, hi = _target_distribution(loss_or_centers)
    k = centers.numel()
    if bias.ndim != 1 or bias.numel() % k != 0:
        raise ValueError(
            f"the bias has shape {tuple(bias.shape)} but the support has {k} bins: expected a "
            f"1-D bias of n_outputs * {k} entries"
        )
    n = bias.numel() // k
    if n_outputs is not None and n_outputs != n:
        raise ValueError(
            f"n_outputs={n_outputs} but the bias has {bias.numel()} entries, {n} outputs of "
            f"{k} bins"
        )
    eps = float(min_prob)
    if not 0.0 < eps < 1.0 / k:
        raise ValueError(f"min_prob must be in (0, 1/{k}) for {k} bins, got {min_prob}")
    v = torch.as_tensor(value, dtype=torch.float64).detach().cpu()
    if v.ndim > 1 or (v.ndim == 1 and v.numel() != n):
        raise ValueError(
            f"value must be a number or have shape ({n},) (one per output), got shape "
            f"{tuple(v.shape)}"
        )
    for x in v.reshape(-1).tolist():
        if not (math.isfinite(x) and lo <= x <= hi):
            raise ValueError(
                f"value={x:g} is outside the support [{lo:g}, {hi:g}]: a categorical head "
                "cannot predict it; widen the support or choose a value inside it"
            )
    mix = k * eps
    c = centers.to(torch.float64)
    v = v.to(c.device).expand(n)
    t = ((v - mix * c.mean()) / (1.0 - mix)).clamp(lo, hi)
    log_p = ((1.0 - mix) * to_probs(t).to(torch.float64) + eps).log()
    return bias.copy_(log_p.reshape(-1))


class CategoricalHead(SupportModule):
    """Linear layer producing ``(*batch, n_outputs, K)`` logits, plus value and probabilities.

    Replaces the ``nn.Linear(in_features, n_outputs)`` that ends a regression or Q-network:
    each of the ``n_outputs`` values (e.g. one per action) gets ``K`` logits over the
    support's bin centres (HL-Gauss) or atoms (Two-Hot, C51).

    Readouts: :meth:`value_from_logits` and :meth:`probs_from_logits` take the logits, like
    the losses' methods of the same names, so they work on the output of an ``nn.Sequential``
    that ends in this head: ``head.value_from_logits(head(x))``.

    At PyTorch's default initialisation the head predicts about the middle of the support
    (the mean of the centres); ``init_value`` starts it at a chosen value instead (see
    :func:`init_categorical_bias_`). ``zero_init`` zeroes the linear layer, as DreamerV3 does
    for its symexp Two-Hot heads: every input then gets uniform probabilities, whose readout
    on a symmetric support is exactly 0 (the readout sums in mirrored pairs on non-uniform
    supports), and the first gradient steps move all predictions alike. It is the default on
    supports built from a transform (:meth:`Support.symexp
    <hlgauss_torch.Support.symexp>`, :meth:`~hlgauss_torch.Support.from_transform`), the
    supports for values of unknown scale.

    Args:
        in_features: Size of the input features.
        centers: ``(K,)`` values the bins stand for, e.g. ``loss.centers``, or a
            :class:`~hlgauss_torch.Support` (e.g. ``loss.support``), whose centres it reads.
        n_outputs: Number of values predicted per input; ``None`` (default) drops that
            dimension, giving ``(*batch, K)`` logits.
        bias: Whether the linear layer has a bias.
        init_value: If given, the starting prediction (a number, or ``(n_outputs,)`` values):
            the bias is set to the log of the two-hot distribution of it on ``centers``.
            :meth:`for_loss` uses the loss's own target distribution instead.
        zero_init: Whether to zero the linear layer's weight and bias (``init_value``, if
            also given, then sets the bias). ``None`` (default): zero it on a support built
            from a transform (``support.transform is not None``), keep PyTorch's
            initialisation otherwise.

    Every argument after ``centers`` is keyword-only.

    References:
        Hafner et al. 2023, "Mastering Diverse Domains through World Models", arXiv
        2301.04104 (the zero-initialised output layer of the symexp Two-Hot heads).

    Attributes:
        support: The :class:`~hlgauss_torch.Support`. Assigning a new one replaces the
            ``centers`` buffer only: the linear layer's rows (one block of ``K`` per output)
            are the caller's to resize.
        centers: ``(K,)`` centres (a buffer).

    Examples:
        >>> import torch
        >>> from hlgauss_torch import HLGaussLoss
        >>> loss_fn = HLGaussLoss(-10.0, 10.0, 51)
        >>> head = CategoricalHead.for_loss(64, loss_fn, n_outputs=4)
        >>> x = torch.randn(8, 64)
        >>> head(x).shape, head.value_from_logits(head(x)).shape
        (torch.Size([8, 4, 51]), torch.Size([8, 4]))
        >>> model = torch.nn.Sequential(torch.nn.Linear(3, 64), torch.nn.ReLU(), head)
        >>> head.value_from_logits(model(torch.randn(8, 3))).shape
        torch.Size([8, 4])
        >>> start = CategoricalHead.for_loss(64, loss_fn, init_value=2.5)
        >>> start.value_from_logits(start(torch.zeros(1, 64))).detach()
        tensor([2.5000])
        >>> from hlgauss_torch import TwoHotLoss
        >>> dreamer = CategoricalHead.for_loss(64, TwoHotLoss.symexp(255))  # zero-initialised
        >>> dreamer.value_from_logits(dreamer(torch.randn(3, 64))).detach()
        tensor([0., 0., 0.])
    """

    centers: Tensor
    _support_buffers = ("centers",)
    _support_kind: ClassVar[SupportKind | None] = None  # either: the head reads the centres

    def __init__(
        self,
        in_features: int,
        centers: Tensor | Sequence[float] | Support,
        *,
        n_outputs: int | None = None,
        bias: bool = True,
        init_value: float | Sequence[float] | Tensor | None = None,
        zero_init: bool | None = None,
    ) -> None:
        super().__init__()
        support = centers if isinstance(centers, Support) else Support.from_centers(centers)
        if n_outputs is not None and n_outputs < 1:
            raise ValueError(f"n_outputs must be >= 1 or None, got {n_outputs}")
        if zero_init is not None and not isinstance(zero_init, bool):
            raise TypeError(f"zero_init must be True, False or None, got {zero_init!r}")
        self.n_outputs = n_outputs
        self.support = support
        self.linear = nn.Linear(in_features, (n_outputs or 1) * self.num_bins, bias=bias)
        if zero_init if zero_init is not None else support.transform is not None:
            with torch.no_grad():
                self.linear.weight.zero_()
                if self.linear.bias is not None:
                    self.linear.bias.zero_()
        if init_value is not None:
            self._init_value(self.centers, init_value)

    def _support_changed(self) -> None:
        self.num_bins = self._support.num_bins

    def _init_value(
        self,
        loss_or_centers: nn.Module | Tensor,
        value: float | Sequence[float] | Tensor,
    ) -> None:
        if self.linear.bias is None:
            raise ValueError("init_value needs the head's bias: build it with bias=True")
        init_categorical_bias_(self.linear, loss_or_centers, value, n_outputs=self.n_outputs)

    @classmethod
    def for_loss(
        cls,
        in_features: int,
        loss: nn.Module,
        *,
        n_outputs: int | None = None,
        bias: bool = True,
        init_value: float | Sequence[float] | Tensor | None = None,
        zero_init: bool | None = None,
    ) -> CategoricalHead:
        """A head on the support of ``loss`` (any loss of this package).

        ``init_value``, if given, starts the head at that prediction with the loss's own
        target distribution (:func:`init_categorical_bias_`). ``zero_init`` is the
        constructor's: by default the layer is zeroed on the supports of
        :meth:`TwoHotLoss.symexp <hlgauss_torch.TwoHotLoss.symexp>` and
        :meth:`HLGaussLoss.symexp <hlgauss_torch.HLGaussLoss.symexp>` (built from a
        transform), DreamerV3's construction.
        """
        support = getattr(loss, "support", None)
        if not isinstance(support, Support):
            raise TypeError(
                f"{type(loss).__name__} has no 'support': pass a loss of this package, or build "
                "the head from centres with CategoricalHead(in_features, centers)"
            )
        head = cls(in_features, support, n_outputs=n_outputs, bias=bias, zero_init=zero_init)
        if init_value is not None:
            head._init_value(loss, init_value)
        return head

    def forward(self, x: Tensor) -> Tensor:
        """Logits ``(*batch, n_outputs, K)`` (or ``(*batch, K)`` if ``n_outputs`` is None)."""
        out = self.linear(x)
        if self.n_outputs is None:
            return out
        return out.unflatten(-1, (self.n_outputs, self.num_bins))

    def _check_logits(self, logits: Tensor) -> None:
        dims = 1 if self.n_outputs is None else 2
        if logits.ndim < dims or logits.shape[-dims:] != self._logits_shape[-dims:]:
            raise ValueError(
                f"logits have shape {tuple(logits.shape)} but this head gives logits of shape "
                f"{('*batch', *self._logits_shape)}"
            )

    @property
    def _logits_shape(self) -> tuple[int, ...]:
        """The logits' trailing shape: ``(n_outputs, K)``, or ``(K,)``."""
        return (self.num_bins,) if self.n_outputs is None else (self.n_outputs, self.num_bins)

    def probs_from_logits(self, logits: Tensor) -> Tensor:
        """Softmax probabilities of this head's logits (e.g. an ``nn.Sequential``'s output).

        ``(*batch, n_outputs, K) -> (*batch, n_outputs, K)`` (or ``(*batch, K)`` if
        ``n_outputs`` is None), in at least float32.
        """
        self._check_logits(logits)
        return F.probs_from_logits(logits)

    def value_from_logits(self, logits: Tensor) -> Tensor:
        """Expected value over the bins of this head's logits, as the losses' method of this name.

        ``(*batch, n_outputs, K) -> (*batch, n_outputs)`` (or ``(*batch, K) -> (*batch)`` if
        ``n_outputs`` is None), in at least float32.
        """
        self._check_logits(logits)
        return F.value_from_logits(logits, self.centers, support=self._support)

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return f"n_outputs={self.n_outputs}, num_bins={self.num_bins}"
