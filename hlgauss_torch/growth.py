"""Exact growth of a categorical model's support during training.

A categorical critic trained on ``[min_value, max_value]`` cannot predict a value outside it.
:func:`grow_support` widens the support in place, without changing what the model predicts:

* the loss's support gains ``below`` bins under its lower end and ``above`` bins over its
  upper end, of the same width as its own (uniform) bins; the old bins keep their exact
  values, and HL-Gauss keeps its ``sigma`` in value units (the same number of bin widths);
* the last layer, whose ``n_outputs * K`` output rows are laid out as ``n_outputs`` groups of
  ``K`` logits (``logits.view(B, n_outputs, K)``), gets the new rows inside each group, with
  zero weights and a bias so low that the new bins take a negligible probability (below);
* the layer's ``weight`` and ``bias`` become new, larger ``nn.Parameter`` objects (autograd
  keeps a leaf's shape in the graphs that use it, so a parameter's ``.data`` cannot change
  shape while the last step's graph lives). Each optimizer passed gets them in place of the
  old ones in its param group, with its state for them (Adam's and AdamW's moments, SGD's
  momentum, ...) extended by zeros for the new rows, the history of a row that never had a
  gradient. References to the old parameters held elsewhere (an optimizer not passed, hooks
  registered on them, a list of parameters) do not follow;
* copies of the layer (target networks, averaged models) get the same new rows, and other
  holders of the same support (a head's centres, a separate
  :class:`~hlgauss_torch.CategoricalProjection`) the same support.

How exact. Let ``L_a`` be the smallest ``logsumexp`` of output ``a``'s old logits over the
reference logits (``logits=``, or the layer's bias, which is the logits at zero features).
The new rows get the bias ``L_a - log(n_new / max_prob)``, so at every reference input the new
bins together hold a probability ``Q <= max_prob``. The old bins' probabilities shrink by the
factor ``1 / (1 + Q)``, hence:

* each prediction moves by at most ``Q * max_j |c_j - v| <= max_prob * (max_value -
  min_value)`` (the new support's ends);
* the cross-entropy against a target with no mass on the new bins (a C51 target, or an
  HL-Gauss/Two-Hot target that lies inside the old support away from its ends) moves by
  ``log(1 + Q) <= max_prob``; its gradient with respect to an old logit by at most ``Q``
  times that logit's probability, and the new logits' gradients are at most ``Q``.

The default ``max_prob = 1e-9`` keeps every change below 1e-6 relative for predictions larger
than a thousandth of the support's span, and below the float32 rounding of the readout
itself. The price of exactness is depth: the new logits start about ``log(n_new / max_prob)``
(some 20 to 25) below the old ones' logsumexp, and take as many steps to climb as an optimizer
needs to move them that far once targets reach the new bins; ``max_prob`` trades one against
the other only logarithmically. Rows whose targets do not come stay dormant: their gradients
are about ``max_prob`` times the features (Adam, which divides by ``sqrt(v) + eps``, moves
them by about ``lr * max_prob / eps`` a step, towards even lower logits). Targets that the old
support clipped (or whose HL-Gauss mass it cut off at an end) do get a different, better
target: that is the purpose of growing.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from .heads import CategoricalHead
from .losses import C51Loss, CategoricalProjection, HLGaussLoss, TwoHotLoss
from .support import Support, SupportModule, padded_range, return_range

__all__ = [
    "SupportGrower",
    "SupportGrowth",
    "bins_to_cover",
    "grow_support",
    "support_from_rewards",
]

CategoricalLoss = HLGaussLoss | TwoHotLoss | C51Loss
_LOSSES = (HLGaussLoss, TwoHotLoss, C51Loss)


@dataclass(frozen=True)
class SupportGrowth:
    """What :func:`grow_support` did: enough to repeat it on a fresh model of the old shape.

    Attributes:
        below: Bins added under the old lower end.
        above: Bins added over the old upper end.
        num_bins: The number of bins ``K`` after growth.
        min_value: The support's lower end after growth.
        max_value: The support's upper end after growth.
        new_bias: The new rows' bias, one number per output (``(n_outputs,)``); pass it as
            ``new_bias=`` to grow another model identically.

    Examples:
        >>> from torch import nn
        >>> from hlgauss_torch import TwoHotLoss
        >>> g = grow_support(TwoHotLoss(0.0, 10.0, 11), nn.Linear(8, 11), below=2, new_bias=-30.0)
        >>> g.num_bins, g.min_value, g.new_bias
        (13, -2.0, (-30.0,))
    """

    below: int
    above: int
    num_bins: int
    min_value: float
    max_value: float
    new_bias: tuple[float, ...]


# --------------------------------------------------------------------------------------------
# The support
# --------------------------------------------------------------------------------------------


def _support_of(module: nn.Module, name: str) -> Support:
    support = getattr(module, "support", None)
    if not isinstance(support, Support):
        raise TypeError(f"{name} ({type(module).__name__}) holds no hlgauss_torch.Support")
    return support


def _spacing(support: Support) -> float:
    """The support's bin width; raises for a non-uniform support, naming the way out."""
    if support.spacing is None:
        w = support.widths
        raise ValueError(
            f"cannot grow a non-uniform support (bin widths from {float(w.min()):.6g} to "
            f"{float(w.max()):.6g}): growth appends bins of the support's one width. Build the "
            "loss on a uniform support (min_value, max_value, num_bins) to grow it, or build a "
            f"wider non-uniform one explicitly (Support.from_{support.kind}(...))"
        )
    return support.spacing


def _grown(support: Support, below: int, above: int) -> Support:
    """``support.grow(below, above)`` (a non-uniform support raises first)."""
    _spacing(support)
    return support.grow(below=below, above=above)


def _holder_support(holder: nn.Module, grown: Support) -> Support:
    """The grown support for a holder of ``loss_support`` (its own kind: edges or centres)."""
    own = _support_of(holder, "a copy")
    if own.kind == grown.kind:
        return grown
    return Support.from_centers(grown.centers)  # a holder of centres beside HL-Gauss's edges


def _check_same_support(holder: nn.Module, loss_support: Support, i: int) -> None:
    """Raises unless ``holder`` (a copy) holds the loss's bins: its edges, or its centres."""
    own = _support_of(holder, f"copies[{i}]")
    same = own == loss_support or (
        own.kind == "centers" and torch.equal(own.centers, loss_support.centers)
    )
    if not same:
        raise ValueError(
            f"copies[{i}] is a {type(holder).__name__} on other bins ({own}) than the loss "
            f"({loss_support}): a support holder in copies must have the loss's edges or centres"
        )


def bins_to_cover(
    loss: nn.Module, low: float, high: float, *, margin: int = 0, max_bins: int | None = None
) -> tuple[int, int]:
    """Bins to add below and above the support so that ``[low, high]`` lies inside it.

    The counts are those :func:`grow_support` takes: whole bins of the support's width, plus
    ``margin`` more on each side that needs growing (HL-Gauss reads values within about one
    sigma of an end inwards, so a margin of a few bins keeps the covered values clear of it).
    With ``max_bins``, the counts are cut so that the support ends with at most that many
    bins, shared between the two sides in proportion to what each needs; the values beyond
    stay outside (and are clipped into the support by the losses).

    Args:
        loss: A loss of this package on a uniform support.
        low: The smallest value to cover.
        high: The largest value to cover (``>= low``).
        margin: Extra bins on each side that grows (``>= 0``).
        max_bins: The most bins the support may have after growth (at least its current
            number), or ``None`` for no cap.

    Returns:
        ``(below, above)``, both 0 when the support already covers ``[low, high]``.

    Examples:
        >>> from hlgauss_torch import HLGaussLoss
        >>> loss_fn = HLGaussLoss(0.0, 10.0, 10)
        >>> bins_to_cover(loss_fn, -0.5, 12.0, margin=1)
        (2, 3)
        >>> bins_to_cover(loss_fn, -0.5, 12.0, margin=1, max_bins=12)
        (0, 2)
    """
    support = _support_of(loss, "loss")
    for arg, v in (("low", low), ("high", high)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            raise ValueError(f"{arg} must be a finite number, got {v!r}")
    if low > high:
        raise ValueError(f"low must be <= high, got low={low}, high={high}")
    _check_count("margin", margin)
    k = support.num_bins
    if max_bins is not None and _check_count("max_bins", max_bins) < k:
        raise ValueError(
            f"max_bins={max_bins} is below the support's {k} bins: the cap must be at least "
            "the number of bins the support starts with"
        )
    lo, hi = support.min_value, support.max_value
    below = above = 0
    if low < lo or high > hi:
        width = _spacing(support)
        if low < lo:
            below = math.ceil((lo - low) / width) + margin
        if high > hi:
            above = math.ceil((high - hi) / width) + margin
    room = math.inf if max_bins is None else max_bins - k
    if below + above > room:
        cut_below = int(room * below // (below + above))
        below, above = cut_below, int(room) - cut_below
    return below, above


def support_from_rewards(
    reward_min: float,
    reward_max: float,
    gamma: float,
    num_bins: int,
    *,
    horizon: int | None = None,
    sigma_ratio: float = 0.75,
    n_sigma: float = 5.0,
) -> tuple[float, float]:
    """A support ``(v_min, v_max)`` for the returns of rewards in ``[reward_min, reward_max]``.

    The return bounds (:func:`~hlgauss_torch.support.return_range`), padded by ``n_sigma``
    HL-Gauss sigmas on each side (:func:`~hlgauss_torch.support.padded_range`), so that no
    return sits at an end, where HL-Gauss reads values inwards. Rewards that are all 0 (a
    sparse task's first steps) give the unit range ``[-1, 1]``, padded, for growth to widen.

    Args:
        reward_min: Smallest per-step reward (finite).
        reward_max: Largest per-step reward (finite).
        gamma: The discount, in ``[0, 1]`` (1 needs a ``horizon``).
        num_bins: The number of bins of the support.
        horizon: Maximum episode length, if known.
        sigma_ratio: HL-Gauss's sigma in bin widths (the padding's unit).
        n_sigma: The padding, in sigmas, on each side.

    Raises:
        ValueError: A non-finite reward bound (name the support with ``v_min`` / ``v_max``
            instead), or arguments :func:`~hlgauss_torch.support.return_range` refuses.

    Examples:
        >>> support_from_rewards(0.0, 1.0, 0.99, 51)  # CartPole: +1 a step
        (-8.620689655, 108.620689655)
    """
    for name, value in (("reward_min", reward_min), ("reward_max", reward_max)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise ValueError(
                f"{name}={value} is not finite: the returns have no bound to pick a support "
                "from; give the support explicitly (v_min, v_max) or rewards with finite bounds"
            )
    if reward_min == reward_max == 0.0:
        lo, hi = -1.0, 1.0
    else:
        lo, hi = return_range(float(reward_min), float(reward_max), gamma, horizon)
    return padded_range(lo, hi, num_bins, sigma_ratio=sigma_ratio, n_sigma=n_sigma)


# --------------------------------------------------------------------------------------------
# The layer
# --------------------------------------------------------------------------------------------


def _check_count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    if value < 0:
        raise ValueError(f"{name} must be >= 0 (a number of bins to add), got {value}")
    return int(value)


def _linear_of(layer: nn.Module, name: str) -> nn.Linear:
    if isinstance(layer, CategoricalHead):
        return layer.linear
    if isinstance(layer, nn.Linear):
        return layer
    raise TypeError(
        f"{name} must be the nn.Linear that outputs the logits or a CategoricalHead, got "
        f"{type(layer).__name__}"
    )


def _outputs_of(layer: nn.Module, loss: nn.Module, n_outputs: int | None, name: str) -> int:
    """How many groups of ``K`` logits ``layer`` outputs; raises when it does not fit ``loss``."""
    k = _support_of(loss, "loss").num_bins
    linear = _linear_of(layer, name)
    width = linear.out_features
    if isinstance(layer, CategoricalHead):
        groups = layer.n_outputs or 1
        if layer.num_bins != k:
            raise ValueError(
                f"{name} is a CategoricalHead over {layer.num_bins} bins but the loss has {k}: "
                "grow the head that was built on this loss's support"
            )
        if n_outputs is not None and n_outputs != groups:
            raise ValueError(f"n_outputs={n_outputs} but the head has n_outputs={groups}")
        return groups
    if n_outputs is not None:
        if isinstance(n_outputs, bool) or not isinstance(n_outputs, numbers.Integral):
            raise TypeError(f"n_outputs must be an integer, got {type(n_outputs).__name__}")
        if n_outputs < 1:
            raise ValueError(f"n_outputs must be >= 1, got {n_outputs}")
        if width != n_outputs * k:
            raise ValueError(
                f"{name} has {width} outputs but n_outputs * K = {n_outputs} * {k} = "
                f"{n_outputs * k}: pass the layer whose outputs are the loss's logits, laid out "
                f"as (n_outputs, K)"
            )
        return int(n_outputs)
    if width % k != 0:
        raise ValueError(
            f"{name} has {width} outputs, not a multiple of the loss's {k} bins: pass the "
            "layer whose outputs are the loss's logits (n_outputs * K of them)"
        )
    return width // k


def _grow_rows(t: Tensor, groups: int, k: int, below: int, above: int, fill: Tensor) -> Tensor:
    """``(groups * k, *rest) -> (groups * (below + k + above), *rest)``, new rows ``fill``.

    ``fill`` is ``(groups,)``: one value per group for every new entry of that group.
    """
    rest = t.shape[1:]
    old = t.detach().reshape(groups, k, *rest)
    f = fill.to(device=t.device, dtype=t.dtype).reshape(groups, 1, *([1] * len(rest)))
    lo = f.expand(groups, below, *rest)
    hi = f.expand(groups, above, *rest)
    return torch.cat([lo, old, hi], 1).reshape(groups * (below + k + above), *rest)


def _one_reference(logits: Any, groups: int, k: int) -> Tensor:
    """``logits`` checked and viewed as ``(batch, groups, k)`` float64."""
    if not isinstance(logits, Tensor):
        raise TypeError(
            f"logits must be a tensor or a list of tensors, got {type(logits).__name__}"
        )
    fits = logits.ndim >= 1 and logits.shape[-1] == groups * k
    fits = fits or (logits.ndim >= 2 and logits.shape[-2:] == (groups, k))
    if not fits or logits.numel() == 0:
        raise ValueError(
            f"logits have shape {tuple(logits.shape)}; expected a non-empty batch of the "
            f"layer's logits before growth, (*batch, {groups * k}) or (*batch, {groups}, {k})"
        )
    ref = logits.detach().to(torch.float64).reshape(-1, groups, k)
    if not bool(torch.isfinite(ref).all()):
        raise ValueError("logits must be finite to place the new rows below them")
    return ref


def _reference_lse(
    linears: Sequence[nn.Linear],
    logits: Tensor | Sequence[Tensor] | None,
    groups: int,
    k: int,
) -> Tensor:
    """The smallest ``logsumexp`` per output over the reference logits, ``(groups,)`` float64.

    The references are ``logits`` (one tensor or several), or else the biases of ``linears``.
    """
    if logits is None:
        refs = [lin.bias.detach().to(torch.float64).reshape(1, groups, k) for lin in linears]
    elif isinstance(logits, Tensor):
        refs = [_one_reference(logits, groups, k)]
    else:
        refs = [_one_reference(t, groups, k) for t in logits]
        if not refs:
            raise ValueError("logits is an empty list: pass at least one batch of logits")
    lse = torch.stack([torch.logsumexp(ref, -1).amin(0).cpu() for ref in refs])
    return lse.amin(0)


def _new_bias(
    new_bias: float | Sequence[float] | Tensor | None,
    linears: Sequence[nn.Linear],
    logits: Tensor | Sequence[Tensor] | None,
    max_prob: float,
    groups: int,
    k: int,
    n_new: int,
) -> Tensor:
    """The new rows' bias, ``(groups,)`` float64 on the CPU."""
    if new_bias is not None:
        if logits is not None:
            raise ValueError("pass either new_bias or logits (to derive it from), not both")
        b = torch.as_tensor(new_bias, dtype=torch.float64).detach().cpu().reshape(-1)
        if b.numel() == 1:
            b = b.expand(groups).clone()
        if b.numel() != groups or not bool(torch.isfinite(b).all()):
            raise ValueError(
                f"new_bias must be a finite number or {groups} finite numbers (one per "
                f"output), got {new_bias!r}"
            )
        return b
    if not (isinstance(max_prob, numbers.Real) and 0.0 < float(max_prob) < 1.0):
        raise ValueError(f"max_prob must be in (0, 1), got {max_prob!r}")
    return _reference_lse(linears, logits, groups, k) - math.log(n_new / float(max_prob))


# --------------------------------------------------------------------------------------------
# The optimizers
# --------------------------------------------------------------------------------------------


def _state_fill(optimizer: torch.optim.Optimizer, param: Tensor, key: str) -> float:
    """The value a state entry starts at for a parameter that has seen no gradient."""
    if isinstance(optimizer, torch.optim.Adagrad) and key == "sum":
        for group in optimizer.param_groups:
            if any(p is param for p in group["params"]):
                return float(group["initial_accumulator_value"])
    return 0.0


def _check_state(optimizer: torch.optim.Optimizer, param: Tensor | None) -> None:
    """Raises unless every tensor in ``param``'s state is a scalar or shaped like ``param``."""
    if param is None:
        return
    for key, value in optimizer.state.get(param, {}).items():
        if isinstance(value, Tensor) and value.numel() > 1 and value.shape != param.shape:
            raise ValueError(
                f"cannot extend {type(optimizer).__name__}'s state {key!r} of shape "
                f"{tuple(value.shape)} for a parameter of shape {tuple(param.shape)}: only "
                "state shaped like its parameter (Adam's and AdamW's moments, SGD's momentum, "
                "RMSprop's averages, ...) can grow with it. Rebuild the optimizer after growth"
            )


def _swap_in_optimizer(
    optimizer: torch.optim.Optimizer,
    old: nn.Parameter,
    new: nn.Parameter,
    groups: int,
    k: int,
    below: int,
    above: int,
) -> None:
    """Puts ``new`` where ``old`` was in ``optimizer``: its param group and its grown state."""
    state = optimizer.state.pop(old, None)
    if state:
        for key, value in list(state.items()):
            if isinstance(value, Tensor) and value.numel() > 1 and value.shape == old.shape:
                fill = torch.full((groups,), _state_fill(optimizer, old, key), dtype=torch.float64)
                state[key] = _grow_rows(value, groups, k, below, above, fill)
        optimizer.state[new] = state
    for group in optimizer.param_groups:
        params = group["params"]
        for i, p in enumerate(params):
            if p is old:
                params[i] = new  # in place: optimizers that keep the list (LBFGS) see it too


# --------------------------------------------------------------------------------------------
# The operation
# --------------------------------------------------------------------------------------------


def _split_copies(
    copies: Iterable[nn.Module], layer: nn.Module, loss: nn.Module, linear: nn.Linear
) -> tuple[list[nn.Linear], list[tuple[int, SupportModule]]]:
    """Sorts ``copies`` into layers (grown like ``layer``) and support holders (numbered).

    A :class:`~hlgauss_torch.CategoricalHead` is both: its linear layer grows, its support
    follows the loss's.
    """
    layers: list[nn.Linear] = []
    holders: list[tuple[int, SupportModule]] = []
    seen = {id(layer), id(loss), id(linear)}
    for i, copy in enumerate(copies):
        if id(copy) in seen:
            raise ValueError(f"copies[{i}] is the layer, the loss or another copy already given")
        seen.add(id(copy))
        if isinstance(copy, (*_LOSSES, CategoricalProjection, CategoricalHead)):
            holders.append((i, copy))
        if isinstance(copy, (*_LOSSES, CategoricalProjection)):
            continue
        other = _linear_of(copy, f"copies[{i}]")
        if id(other) in seen and other is not copy:
            raise ValueError(f"copies[{i}] wraps a layer already given")
        seen.add(id(other))
        if (other.in_features, other.out_features) != (linear.in_features, linear.out_features):
            raise ValueError(
                f"copies[{i}] maps {other.in_features} -> {other.out_features} features but the "
                f"layer maps {linear.in_features} -> {linear.out_features}: a copy must have "
                "the layer's shape"
            )
        if (other.bias is None) != (linear.bias is None):
            raise ValueError(f"copies[{i}] and the layer differ in having a bias")
        layers.append(other)
    return layers, holders


@torch.no_grad()
def grow_support(
    loss: CategoricalLoss,
    layer: nn.Linear | CategoricalHead,
    *,
    below: int = 0,
    above: int = 0,
    n_outputs: int | None = None,
    optimizers: Iterable[torch.optim.Optimizer] = (),
    copies: Iterable[nn.Module] = (),
    logits: Tensor | Sequence[Tensor] | None = None,
    max_prob: float = 1e-9,
    new_bias: float | Sequence[float] | Tensor | None = None,
) -> SupportGrowth:
    """Widens ``loss``'s support and ``layer``'s logits in place, keeping every prediction.

    Appends ``below`` bins under the support's lower end and ``above`` bins over its upper
    end, of the support's own width, to the loss, to the layer (new rows of zero weights and
    a low bias), to the optimizers' state and to the copies; see the module docstring for how
    little the predictions, losses and gradients move. Call it between optimizer steps.

    Args:
        loss: An :class:`~hlgauss_torch.HLGaussLoss`, :class:`~hlgauss_torch.TwoHotLoss` or
            :class:`~hlgauss_torch.C51Loss` on a uniform support.
        layer: The ``nn.Linear`` that outputs the logits, ``(B, in) -> (B, n_outputs * K)``
            read as ``(B, n_outputs, K)``, or the :class:`~hlgauss_torch.CategoricalHead` on
            the loss's support. It needs a bias.
        below: Bins to add under the lower end (``>= 0``).
        above: Bins to add over the upper end (``>= 0``).
        n_outputs: Values the layer predicts per input (e.g. one per action); by default its
            width divided by ``K``. Given, it is checked against the layer.
        optimizers: Every optimizer that holds the layer's (or a copy's) parameters: each
            gets the new parameters in the old ones' places, with its state for them grown.
        copies: Modules that follow: layers of the same shape (``nn.Linear`` or
            ``CategoricalHead``, e.g. a target network's last layer), which get the same new
            rows, and other holders of the support (a loss or
            :class:`~hlgauss_torch.CategoricalProjection` on the same bins), which get the
            same new support.
        logits: Optional ``(*batch, n_outputs * K)`` or ``(*batch, n_outputs, K)`` logits of
            inputs the model sees, before growth, or a list of such batches (e.g. one per
            critic of an ensemble grown together through ``copies``): the new rows, the same
            in the layer and every copy, are placed below all of them. By default the
            references are the biases of the layer and its copies (their logits at zero
            features); pass a batch when the features move the logits far from them.
        max_prob: The most probability the new bins may take together at the reference
            logits, in ``(0, 1)``.
        new_bias: Instead of ``logits`` and ``max_prob``, the new rows' bias: a number or one
            per output (``SupportGrowth.new_bias`` of an earlier growth repeats it).

    Returns:
        A :class:`SupportGrowth` record (the counts, the new support's ends and bins, the new
        rows' bias).

    Raises:
        TypeError: ``loss`` is not a categorical loss of this package, ``layer`` not an
            ``nn.Linear`` or ``CategoricalHead``, or a count not an integer.
        ValueError: A negative count, a non-uniform support, a layer whose width is not
            ``n_outputs * K``, a layer without a bias, a copy of another shape, or optimizer
            state that cannot grow. Nothing is changed when it raises.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from hlgauss_torch import HLGaussLoss
        >>> loss_fn = HLGaussLoss(0.0, 10.0, 20)
        >>> net = nn.Sequential(nn.Linear(4, 32), nn.ReLU(), nn.Linear(32, 2 * 20))
        >>> opt = torch.optim.Adam(net.parameters())
        >>> x = torch.randn(8, 4)
        >>> before = loss_fn.value_from_logits(net(x).view(8, 2, 20))
        >>> g = grow_support(loss_fn, net[-1], above=10, optimizers=[opt], logits=net(x))
        >>> g.num_bins, g.max_value
        (30, 15.0)
        >>> after = loss_fn.value_from_logits(net(x).view(8, 2, 30))
        >>> bool(torch.allclose(after, before, rtol=1e-6, atol=1e-6))
        True
    """
    if not isinstance(loss, _LOSSES):
        raise TypeError(
            "loss must be an HLGaussLoss, TwoHotLoss or C51Loss, got " + type(loss).__name__
        )
    below, above = _check_count("below", below), _check_count("above", above)
    linear = _linear_of(layer, "layer")
    groups = _outputs_of(layer, loss, n_outputs, "layer")
    if linear.bias is None:
        raise ValueError(
            "the layer has no bias: the new rows need one to start below the old logits; "
            "build the last layer with bias=True"
        )
    copy_layers, holders = _split_copies(copies, layer, loss, linear)
    support = loss.support
    for i, holder in holders:
        _check_same_support(holder, support, i)
    k = support.num_bins
    if below + above == 0:
        return SupportGrowth(0, 0, k, support.min_value, support.max_value, ())
    grown = _grown(support, below, above)
    optimizers = list(optimizers)
    for opt in optimizers:
        for lin in (linear, *copy_layers):
            _check_state(opt, lin.weight)
            _check_state(opt, lin.bias)
    bias = _new_bias(new_bias, [linear, *copy_layers], logits, max_prob, groups, k, below + above)

    # every check passed: from here on nothing raises
    loss.support = grown
    for _, holder in holders:
        holder.support = _holder_support(holder, grown)
    if isinstance(layer, CategoricalHead):
        layer.support = grown
    for lin in (linear, *copy_layers):
        _grow_linear(lin, optimizers, groups, k, below, above, bias)
    return SupportGrowth(
        below, above, grown.num_bins, grown.min_value, grown.max_value, tuple(bias.tolist())
    )


def _grow_linear(
    linear: nn.Linear,
    optimizers: list[torch.optim.Optimizer],
    groups: int,
    k: int,
    below: int,
    above: int,
    bias: Tensor,
) -> None:
    """Replaces ``linear``'s parameters by grown ones (zero weights, ``bias``) everywhere.

    New ``nn.Parameter`` objects, not new ``.data``: autograd keeps the shape of a leaf in the
    graphs that use it, so a graph still alive from the last step (the previous loss) would
    make the next backward fail on a parameter whose ``.data`` changed shape.
    """
    zeros = torch.zeros(groups, dtype=torch.float64)
    for name, fill in (("weight", zeros), ("bias", bias)):
        old = getattr(linear, name)
        new = nn.Parameter(
            _grow_rows(old, groups, k, below, above, fill), requires_grad=old.requires_grad
        )
        if old.grad is not None:
            new.grad = _grow_rows(old.grad, groups, k, below, above, zeros)
        for opt in optimizers:
            _swap_in_optimizer(opt, old, new, groups, k, below, above)
        setattr(linear, name, new)
    linear.out_features = groups * (k + below + above)


# --------------------------------------------------------------------------------------------
# Automatic growth
# --------------------------------------------------------------------------------------------


class SupportGrower:
    """Grows a support exactly whenever too many targets fall outside it, up to a bin cap.

    Call :meth:`update` once in a while (e.g. once per batch of updates) with the fraction of
    recent targets outside the support and their range. When the fraction passes
    ``threshold``, the support grows (:func:`grow_support`) to cover the range with
    ``margin`` bins to spare on each side that needs them, and at least ``min_step`` of its
    bins, so that a support chasing slowly rising targets grows in few larger steps. At
    ``max_bins`` it stops: the targets beyond are clipped into the support by the losses, and
    :attr:`capped` says so.

    Args:
        max_bins: The most bins the support may grow to.
        threshold: The fraction of targets outside the support above which it grows, in
            ``[0, 1)``.
        margin: Bins beyond the targets' range added on each side that grows (``>= 0``). The
            default, 4, keeps the covered targets 5 HL-Gauss sigmas (0.75 bin widths each)
            inside the ends.
        min_step: The smallest growth on a side that grows, as a fraction of the support's
            bins, in ``[0, 1]``.

    Attributes:
        history: One :class:`SupportGrowth` per growth, oldest first.
        capped: Whether the last :meth:`update` wanted more bins than ``max_bins`` allowed.

    Examples:
        >>> import torch
        >>> from torch import nn
        >>> from hlgauss_torch import HLGaussLoss
        >>> loss_fn, last = HLGaussLoss(0.0, 10.0, 20), nn.Linear(32, 20)
        >>> grower = SupportGrower(max_bins=40)
        >>> grower.update(loss_fn, last, fraction=0.2, low=0.5, high=12.3).num_bins
        29
        >>> grower.update(loss_fn, last, fraction=0.0, low=0.5, high=12.3) is None
        True
    """

    def __init__(
        self,
        max_bins: int,
        *,
        threshold: float = 0.01,
        margin: int = 4,
        min_step: float = 0.1,
    ) -> None:
        self.max_bins: int = _check_count("max_bins", max_bins)
        if not (isinstance(threshold, numbers.Real) and 0.0 <= float(threshold) < 1.0):
            raise ValueError(f"threshold must be in [0, 1), got {threshold!r}")
        if not (isinstance(min_step, numbers.Real) and 0.0 <= float(min_step) <= 1.0):
            raise ValueError(f"min_step must be in [0, 1], got {min_step!r}")
        self.threshold: float = float(threshold)
        self.margin: int = _check_count("margin", margin)
        self.min_step: float = float(min_step)
        self.history: list[SupportGrowth] = []
        self.capped: bool = False

    def check(self, num_bins: int) -> None:
        """Raises ``ValueError`` if a support of ``num_bins`` bins starts above the cap."""
        if num_bins > self.max_bins:
            raise ValueError(
                f"max_bins={self.max_bins} is below the support's {num_bins} bins: the cap "
                "must be at least the number of bins the support starts with"
            )

    def update(
        self,
        loss: CategoricalLoss,
        layer: nn.Linear | CategoricalHead,
        *,
        fraction: float,
        low: float,
        high: float,
        **growth: Any,
    ) -> SupportGrowth | None:
        """Grows the support if more than ``threshold`` of the targets lay outside it.

        Args:
            loss: The loss whose support grows.
            layer: Its last layer or head, as for :func:`grow_support`.
            fraction: The fraction of the recent targets outside the support.
            low: The smallest recent (finite) target.
            high: The largest recent (finite) target.
            **growth: :func:`grow_support`'s other keyword arguments (``optimizers``,
                ``copies``, ``logits``, ``n_outputs``, ...).

        Returns:
            The growth, or ``None`` when the support did not grow (few targets outside, or
            none of them representable under the cap).
        """
        self.check(loss.num_bins)
        self.capped = False
        if not fraction > self.threshold or not (math.isfinite(low) and math.isfinite(high)):
            return None
        below, above = bins_to_cover(loss, low, high, margin=self.margin)
        step = math.ceil(self.min_step * loss.num_bins)
        below = max(below, step) if below else 0
        above = max(above, step) if above else 0
        room = self.max_bins - loss.num_bins
        if below + above > room:
            self.capped = True
            cut_below = room * below // (below + above)
            below, above = cut_below, room - cut_below
        if below + above == 0:
            return None
        done = grow_support(loss, layer, below=below, above=above, **growth)
        self.history.append(done)
        return done
