"""Functional core: target constructions, cross-entropies and readouts.

Everything the modules in :mod:`hlgauss_torch.losses` do lives here once, as the maths with
its argument checks; where faster implementations of the same maths exist (the native
kernels; a window of bins per row for large batches), the choice is made behind one private
call (:mod:`hlgauss_torch._cross_entropy`). Conventions:

* bins are always the **last** dimension: logits and probabilities are ``(*batch, K)``;
* scalar targets are ``(*batch)`` or ``(*batch, 1)`` (the layout of Stable-Baselines3);
* computation happens in at least float32 (bf16/fp16 logits are upcast, autocast is
  disabled inside), and losses are returned in that dtype;
* targets never receive a gradient;
* ``edges`` are the ``K + 1`` bin edges of HL-Gauss; ``centers`` are the ``K`` values the bins
  stand for (HL-Gauss's bin centres, the atoms of Two-Hot and C51), the ones readouts average.

References:
    Farebrother et al. 2024, "Stop Regressing: Training Value Functions via Classification for
    Scalable Deep RL", arXiv 2403.03950 (§3, Appendix A). Imani & White 2018, "Improving
    Regression Performance with Distributional Losses" (HL-Gauss). Bellemare et al. 2017,
    "A Distributional Perspective on Reinforcement Learning", arXiv 1707.06887 (C51).
    Schrittwieser et al. 2020, "Mastering Atari, Go, Chess and Shogi by Planning with a Learned
    Model", arXiv 1911.08265 (Two-Hot).
"""

from __future__ import annotations

import torch
from torch import Tensor

from . import _cross_entropy, _targets
from ._autograd import no_autocast
from ._validation import (
    NAN_POLICIES,
    OUT_OF_RANGE,
    REDUCTIONS,
    NanPolicy,
    OutOfRange,
    Reduction,
    as_batch,
    check_bins,
    check_choice,
    check_same_device,
    check_support_device,
    compute_dtype,
)
from ._validation import min_width as edges_min_width
from .support import Support

__all__ = [
    "categorical_entropy",
    "categorical_projection",
    "cross_entropy_with_probs",
    "hl_gauss_loss",
    "hl_gauss_probs",
    "out_of_support_fraction",
    "probs_from_logits",
    "probs_to_value",
    "two_hot_loss",
    "two_hot_probs",
    "value_from_logits",
]

# --------------------------------------------------------------------------------------------
# HL-Gauss
# --------------------------------------------------------------------------------------------


def hl_gauss_probs(
    target: Tensor,
    edges: Tensor,
    sigma: float,
    *,
    out_of_range: OutOfRange = "clip",
    support: Support | None = None,
) -> Tensor:
    """HL-Gauss target distribution (paper §3.1, Imani & White 2018).

    ``p_i = Phi((e_{i+1} - y) / sigma) - Phi((e_i - y) / sigma)``, renormalised over the
    support. Finite, non-negative and summing to 1 for every finite or infinite target.

    On a non-uniform ``support`` the Gaussian is built where its bins are uniform (see
    :func:`hl_gauss_loss`): ``p_i = Phi((u_{i+1} - f(y)) / sigma) - Phi((u_i - f(y)) / sigma)``.

    Args:
        target: ``(*batch)`` targets ``y`` in value units.
        edges: ``(K + 1,)`` increasing bin edges.
        sigma: Standard deviation of the Gaussian (> 0): in value units, or in the uniform
            space's units on a non-uniform ``support``.
        out_of_range: What a target outside ``[edges[0], edges[-1]]`` means. ``"clip"``
            (default): it is clipped to the nearest end, so its distribution is the one of the
            end value (82% of the mass in the end bin for ``sigma = 0.75`` bins). ``"truncate"``:
            the paper's listing, the Gaussian at ``y`` renormalised over the support, which
            tends to one-hot on the end bin as ``y`` moves away (computed in log space, so it
            never turns into 0/0 as the listing does about 6 sigma out).
        support: The :class:`~hlgauss_torch.Support` of ``edges``, when known (the modules
            pass theirs): its narrowest bin saves ``"truncate"`` a device read per call, and
            a non-uniform one gives the space where the Gaussian is built.

    Returns:
        ``(*batch, K)`` probabilities in at least float32.

    Examples:
        >>> import torch
        >>> edges = torch.linspace(-1.0, 1.0, 5)
        >>> p = hl_gauss_probs(torch.tensor([0.0, 1e30]), edges, sigma=0.375)
        >>> p.sum(-1)
        tensor([1., 1.])
    """
    check_choice("out_of_range", out_of_range, OUT_OF_RANGE)
    if support is None:
        return _targets.hl_gauss_dense(target, edges, sigma, out_of_range, None)
    min_width, uniform = _geometry(support, edges, "edges")
    if uniform is None:
        target, edges, min_width, _ = _uniform_space(
            support, target, edges, compute_dtype(target.dtype)
        )
    return _targets.hl_gauss_dense(target, edges, sigma, out_of_range, min_width)


def _uniform_space(
    support: Support, target: Tensor, edges: Tensor, dtype: torch.dtype
) -> tuple[Tensor, Tensor, float, tuple[float, float]]:
    """A target on non-uniform edges, moved to where HL-Gauss builds its Gaussian.

    Returns ``(u, grid, grid_width, (u_0, grid_width))``: the target in the support's uniform
    space (:meth:`~hlgauss_torch.Support.to_grid`; in ``dtype``, with no gradient), the grid
    on the edges' device, its width, and the uniform geometry the kernels take.
    """
    check_support_device(target, edges, "edges", "target")
    y = target.detach()
    u = support.to_grid(y if y.dtype == dtype else y.to(dtype), edges)
    grid = support.grid_on(edges.device, edges.dtype)
    width = support.grid_width
    return u, grid, width, (float(support._grid[0]), width)  # type: ignore[index]


def _geometry(
    support: Support, bins: Tensor, name: str
) -> tuple[float, tuple[float, float] | None]:
    """The narrowest width and ``(origin, spacing)`` (uniform supports) of ``support``.

    Raises unless ``support`` has as many entries as ``bins`` (its tensor on the logits' device).
    """
    entries = support.num_bins + (name == "edges")
    if entries != bins.numel():
        raise ValueError(
            f"support has {entries} {name} but {name} has {bins.numel()}: pass the support "
            f"that {name} come from"
        )
    spacing = support.spacing
    return support.min_width, None if spacing is None else (support.min_value, spacing)


def hl_gauss_loss(
    logits: Tensor,
    target: Tensor,
    edges: Tensor,
    sigma: float,
    *,
    reduction: Reduction = "mean",
    weight: Tensor | None = None,
    mask: Tensor | None = None,
    out_of_range: OutOfRange = "clip",
    nan_policy: NanPolicy = "raise",
    validate_args: bool = True,
    support: Support | None = None,
) -> Tensor:
    """HL-Gauss cross-entropy ``CE(p(y), logits)`` (paper §3.1, eq. 3.1).

    A drop-in for ``F.mse_loss(value, target)``: a categorical head's logits are trained
    towards a Gaussian of width ``sigma`` around each target, integrated over the bins.

    **Non-uniform bins.** One ``sigma`` in value units cannot suit bins of different widths:
    on symlog edges over ``+-3000`` (101 bins) the mean width is 59, the inner bins 0.17, so
    ``0.75 x`` the mean spreads a target near 0 over dozens of bins. Given a non-uniform
    ``support``, the Gaussian is therefore built in the support's uniform space (its
    :attr:`~hlgauss_torch.Support.grid`, bins ``u_i = f(e_i)`` all ``du`` wide, with
    ``f = support.to_grid``: the support's transform, e.g. symlog, or the piecewise-linear
    map through arbitrary edges): ``p_i = Phi((u_{i+1} - f(y)) / sigma) - Phi((u_i - f(y))
    / sigma)``, with ``sigma`` in that space's units (``sigma = 0.75 du``: mass on about six
    bins wherever the target lies). As ``f`` is increasing, ``P(e_i <= Y < e_{i+1})`` for
    ``f(Y) ~ N(f(y), sigma^2)`` is exactly this ``p_i``: the target is the distribution of a
    value whose transform is Gaussian (a log-normal-like spread on symlog bins, relative to
    ``1 + |y|``). Clipping (``f(clip(y)) = clip(f(y))``) and truncation are the same in
    either space. The readout stays ``sum_i p_i c_i`` at the bins' centres in value units.
    Without ``support``, the Gaussian is built over ``edges`` in value units.

    Args:
        logits: ``(*batch, K)`` unnormalised log-probabilities; any float dtype (bf16/fp16 are
            computed in float32).
        target: ``(*batch)`` or ``(*batch, 1)`` regression targets in value units.
        edges: ``(K + 1,)`` increasing bin edges.
        sigma: Gaussian standard deviation in value units (> 0).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (shape ``(*batch)``).
        weight: Optional ``(*batch)`` per-element weights (e.g. importance weights);
            ``"mean"`` is then ``(weight * loss).mean()``, divided by the element count (not
            by the weights' sum).
        mask: Optional ``(*batch)`` bool; ``False`` elements contribute exactly 0 to the loss
            and their logits get a zero gradient (selected with ``where``, so a NaN or inf in
            their target, logits or weight cannot leak), and ``"mean"`` divides by the number
            of ``True`` elements (0 if none).
        out_of_range: ``"clip"`` (default) or ``"truncate"``, see :func:`hl_gauss_probs`.
        nan_policy: ``"raise"`` (default): a NaN target raises ``ValueError`` (checked in eager
            mode only). ``"ignore"``: NaN targets are masked out.
        validate_args: ``False`` skips the NaN check (which costs a device sync).
        support: The :class:`~hlgauss_torch.Support` of ``edges``, when known (the modules
            pass theirs): its narrowest bin width and uniform spacing save a device read per
            call and let uniform bins take an arithmetic bin lookup; a non-uniform one gives
            the space where the Gaussian is built (above), with ``sigma`` in its units.

    Returns:
        The loss in at least float32: a scalar, or ``(*batch)`` for ``reduction="none"``.

    Examples:
        >>> import torch
        >>> edges = torch.linspace(-10.0, 10.0, 52)
        >>> logits = torch.zeros(8, 51, requires_grad=True)
        >>> loss = hl_gauss_loss(logits, torch.randn(8), edges, sigma=0.75 * 20 / 51)
        >>> loss.backward()
        >>> round(loss.item(), 4)  # log(51): a uniform prediction
        3.9318
    """
    check_choice("reduction", reduction, REDUCTIONS)
    check_choice("out_of_range", out_of_range, OUT_OF_RANGE)
    check_choice("nan_policy", nan_policy, NAN_POLICIES)
    check_support_device(logits, edges, "edges", "logits")  # before any read of the edges
    if support is None:
        min_width, uniform = edges_min_width(edges), None
    else:
        min_width, uniform = _geometry(support, edges, "edges")
        if uniform is None:  # uniform bins in the support's uniform space
            dtype = compute_dtype(logits.dtype)
            target, edges, min_width, uniform = _uniform_space(support, target, edges, dtype)
    return _cross_entropy.hl_gauss_ce(
        logits, target, edges, sigma, reduction, weight, mask, out_of_range, nan_policy,
        validate_args, min_width, uniform,
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Two-Hot
# --------------------------------------------------------------------------------------------


def two_hot_probs(target: Tensor, centers: Tensor) -> Tensor:
    """Two-Hot target distribution (paper §3.1, eq. 3.3 with the weights the right way round).

    For ``z_i <= y <= z_{i+1}``: ``p_i = (z_{i+1} - y) / (z_{i+1} - z_i)`` and
    ``p_{i+1} = (y - z_i) / (z_{i+1} - z_i)``, so ``sum_i p_i z_i = y`` exactly. Targets
    outside ``[z_0, z_{K-1}]`` are clipped to the nearest end.

    Args:
        target: ``(*batch)`` targets in value units.
        centers: ``(K,)`` increasing centres (atoms).

    Returns:
        ``(*batch, K)`` probabilities.

    Examples:
        >>> import torch
        >>> two_hot_probs(torch.tensor([0.25, 1.0]), torch.tensor([-1.0, 0.0, 1.0]))
        tensor([[0.0000, 0.7500, 0.2500],
                [0.0000, 0.0000, 1.0000]])
    """
    check_support_device(target, centers, "centers", "target")
    index, weights = _targets.two_hot_pair(target, centers)
    out = torch.zeros((*target.shape, centers.numel()), dtype=weights.dtype, device=weights.device)
    return out.scatter_add_(-1, index, weights)


def two_hot_loss(
    logits: Tensor,
    target: Tensor,
    centers: Tensor,
    *,
    reduction: Reduction = "mean",
    weight: Tensor | None = None,
    mask: Tensor | None = None,
    nan_policy: NanPolicy = "raise",
    validate_args: bool = True,
    support: Support | None = None,
) -> Tensor:
    """Two-Hot cross-entropy (paper §3.1; MuZero's value loss).

    Args:
        logits: ``(*batch, K)`` logits over the centres.
        target: ``(*batch)`` or ``(*batch, 1)`` targets, clipped into ``[z_0, z_{K-1}]``.
        centers: ``(K,)`` increasing centres (atoms).
        reduction: As in :func:`hl_gauss_loss`.
        weight: As in :func:`hl_gauss_loss`.
        mask: As in :func:`hl_gauss_loss`.
        nan_policy: As in :func:`hl_gauss_loss`.
        validate_args: As in :func:`hl_gauss_loss`.
        support: The :class:`~hlgauss_torch.Support` of ``centers``, when known: uniform
            centres then take an arithmetic pair lookup.

    Returns:
        The loss in at least float32.

    Examples:
        >>> import torch
        >>> z = torch.linspace(0.0, 1.0, 3)
        >>> logits = torch.tensor([[0.0, 50.0, 50.0]])
        >>> round(two_hot_loss(logits, torch.tensor([0.75]), z).item(), 4)  # -log(0.5)
        0.6931
    """
    check_choice("reduction", reduction, REDUCTIONS)
    check_choice("nan_policy", nan_policy, NAN_POLICIES)
    uniform = None if support is None else _geometry(support, centers, "centers")[1]
    return _cross_entropy.two_hot_ce(
        logits, target, centers, reduction, weight, mask, nan_policy, validate_args, uniform
    )


# --------------------------------------------------------------------------------------------
# C51
# --------------------------------------------------------------------------------------------


def categorical_projection(
    next_probs: Tensor,
    rewards: Tensor,
    discounts: Tensor | float,
    dones: Tensor,
    centers: Tensor,
) -> Tensor:
    """C51's projection of ``r + gamma (1 - done) Z'`` onto the centres (paper eq. 3.4).

    Each atom ``z_j`` of the next-state distribution moves to ``Tz_j = r + gamma (1 - d) z_j``
    (clamped to ``[z_0, z_{K-1}]``) and its probability is split between the two atoms around
    it by linear interpolation. Vectorised with two ``scatter_add`` calls along the atom
    dimension: indices stay inside each row, mass is conserved when ``Tz`` lands exactly on
    an atom, at both clamped ends and for terminal rows, and nothing leaves the device.

    Args:
        next_probs: ``(*batch, K)`` probabilities of the bootstrap distribution (e.g. of the
            target network's greedy action).
        rewards: ``(*batch)`` or ``(*batch, 1)`` rewards (n-step returns for n-step targets).
        discounts: A float or ``(*batch)`` / ``(*batch, 1)`` per-sample discounts (e.g.
            ``gamma ** n``).
        dones: ``(*batch)`` or ``(*batch, 1)`` terminal flags (bool or 0/1 floats); a terminal
            row's target is the projection of a point mass at its reward.
        centers: ``(K,)`` increasing centres (atoms).

    Returns:
        ``(*batch, K)`` target probabilities on the centres, with no gradient.

    Examples:
        >>> import torch
        >>> z = torch.tensor([0.0, 1.0, 2.0])
        >>> q = torch.tensor([[0.0, 1.0, 0.0]])
        >>> categorical_projection(q, torch.tensor([0.5]), 1.0, torch.tensor([False]), z)
        tensor([[0.0000, 0.5000, 0.5000]])
    """
    k = centers.numel()
    check_bins(next_probs, k, "next_probs")
    check_support_device(next_probs, centers, "centers", "next_probs")
    discount_tensor = discounts if isinstance(discounts, Tensor) else None
    check_same_device(
        next_probs, "next_probs", rewards=rewards, discounts=discount_tensor, dones=dones
    )
    batch = next_probs.shape[:-1]
    dtype = compute_dtype(next_probs.dtype)
    with torch.no_grad():
        q = next_probs.detach().to(dtype)
        r = as_batch(rewards, batch, "rewards", "next_probs").to(dtype)
        d = as_batch(dones, batch, "dones", "next_probs").to(dtype)
        if isinstance(discounts, Tensor) and discounts.ndim > 0:
            g = as_batch(discounts, batch, "discounts", "next_probs").to(dtype)
        else:
            g = torch.as_tensor(discounts, dtype=dtype, device=q.device)
        return _cross_entropy.projection(q, r, g, d, centers)


def cross_entropy_with_probs(
    logits: Tensor,
    target_probs: Tensor,
    *,
    reduction: Reduction = "mean",
    weight: Tensor | None = None,
    mask: Tensor | None = None,
) -> Tensor:
    """``CE(p, logits) = -sum_i p_i log_softmax(logits)_i`` over the last dimension.

    Unlike ``F.cross_entropy(logits, probs)``, which takes classes from dimension 1, this
    always uses the last dimension, so ``(B, T, K)`` inputs give per-element losses. Target
    rows must sum to 1 (e.g. from :func:`categorical_projection`); they get no gradient.

    Args:
        logits: ``(*batch, K)``.
        target_probs: ``(*batch, K)``.
        reduction: As in :func:`hl_gauss_loss`.
        weight: As in :func:`hl_gauss_loss`.
        mask: As in :func:`hl_gauss_loss`.

    Examples:
        >>> import torch
        >>> p = torch.tensor([[0.5, 0.5]])
        >>> round(cross_entropy_with_probs(torch.zeros(1, 2), p).item(), 4)
        0.6931
    """
    check_choice("reduction", reduction, REDUCTIONS)
    return _cross_entropy.probs_ce(logits, target_probs, reduction, weight, mask)


# --------------------------------------------------------------------------------------------
# readouts and diagnostics
# --------------------------------------------------------------------------------------------


def _balanced(support: Support | None, centers: Tensor) -> bool:
    """Whether a readout on ``centers`` sums in symmetric pairs: on a non-uniform ``support``."""
    if support is None:
        return False
    if support.num_bins != centers.numel():
        raise ValueError(
            f"support has {support.num_bins} bins but centers has {centers.numel()}: pass the "
            "support that centers come from"
        )
    return not support.is_uniform


def probs_to_value(probs: Tensor, centers: Tensor, *, support: Support | None = None) -> Tensor:
    """Expected value ``sum_i p_i c_i`` of ``(*batch, K)`` probabilities; returns ``(*batch)``.

    On a non-uniform ``support`` (e.g. :meth:`~hlgauss_torch.Support.symexp`, centres up to
    ``+-4.85e8``) a left-to-right sum rounds at the scale of the largest centres: the float32
    readout of uniform probabilities on DreamerV3's 255 bins would be -0.25, not 0. There
    the sum is taken in mirrored pairs, ``sum_{i < m} (p_i c_i + p_{K-1-i} c_{K-1-i})`` (plus
    the middle term for odd ``K``), as DreamerV3 does: each pair's large terms cancel before
    they are added up, and on a symmetric support (``c_{K-1-i} = -c_i``) symmetric
    probabilities read out exactly 0 in any precision. Uniform supports keep the one matrix
    product, which is several times faster at the sizes of a training step (the rounding
    is then at the scale of the support's ends, which are the value's own).

    Args:
        probs: ``(*batch, K)`` probabilities.
        centers: ``(K,)`` bin centres or atoms.
        support: The :class:`~hlgauss_torch.Support` of ``centers``, when known (the modules
            and heads pass theirs): a non-uniform one takes the paired sum.

    References:
        Hafner et al. 2023, "Mastering Diverse Domains through World Models", arXiv
        2301.04104 (the symmetric sum of the Two-Hot readout).

    Examples:
        >>> import torch
        >>> probs_to_value(torch.tensor([0.25, 0.75]), torch.tensor([0.0, 4.0]))
        tensor(3.)
        >>> from hlgauss_torch import Support
        >>> s = Support.symexp(255)
        >>> probs_to_value(torch.full((255,), 1 / 255), s.centers, support=s)
        tensor(0.)
    """
    check_bins(probs, centers.numel(), "probs")
    check_support_device(probs, centers, "centers", "probs")
    balanced = _balanced(support, centers)
    dtype = compute_dtype(probs.dtype)
    with no_autocast(probs.device.type):
        return _cross_entropy.expectation(probs.to(dtype), centers.to(dtype), balanced)


def value_from_logits(logits: Tensor, centers: Tensor, *, support: Support | None = None) -> Tensor:
    """Expected value of ``softmax(logits)`` over ``centers``: ``(*batch, K) -> (*batch)``.

    The readout of every loss, head and policy. Computed in at least float32 (the logits'
    dtype if wider, autocast off), differentiable with respect to the logits. Where no
    gradient is needed (``torch.no_grad()``, or logits and centres that do not require one),
    large CPU batches take the native kernel: one pass, no ``(*batch, K)`` probabilities (a
    categorical DQN's TD targets, PPO's value readout). On a non-uniform ``support`` the sum
    is the paired one of :func:`probs_to_value` (in PyTorch: the kernel sums left to right),
    so that zero logits on a symmetric support read out exactly 0.

    Examples:
        >>> import torch
        >>> value_from_logits(torch.zeros(3), torch.tensor([-1.0, 0.0, 4.0]))
        tensor(1.)
        >>> from hlgauss_torch import Support
        >>> s = Support.symexp(255)
        >>> value_from_logits(torch.zeros(2, 255), s.centers, support=s)
        tensor([0., 0.])
    """
    check_bins(logits, centers.numel())
    check_support_device(logits, centers, "centers", "logits")
    return _cross_entropy.softmax_value(logits, centers, _balanced(support, centers))


def probs_from_logits(logits: Tensor, num_bins: int | None = None) -> Tensor:
    """Predicted probabilities ``softmax(logits)``: ``(*batch, K) -> (*batch, K)``.

    In at least float32 (the dtype rule of :func:`value_from_logits`). ``num_bins``, if given,
    is checked against the last dimension.

    Examples:
        >>> import torch
        >>> probs_from_logits(torch.zeros(2, 4), num_bins=4)[0]
        tensor([0.2500, 0.2500, 0.2500, 0.2500])
    """
    if num_bins is not None:
        check_bins(logits, num_bins)
    dtype = compute_dtype(logits.dtype)
    with no_autocast(logits.device.type):
        return torch.softmax(logits.to(dtype), dim=-1)


def categorical_entropy(logits: Tensor) -> Tensor:
    """Entropy (nats) of ``softmax(logits)`` over the last dimension: ``(*batch)``.

    Examples:
        >>> import torch
        >>> round(categorical_entropy(torch.zeros(4)).item(), 4)  # log(4)
        1.3863
    """
    dtype = compute_dtype(logits.dtype)
    logp = torch.log_softmax(logits.to(dtype), dim=-1)
    p = logp.exp()
    return -(p * torch.where(p == 0, 0.0, logp)).sum(-1)  # 0 log 0 = 0 (a -inf logit)


def out_of_support_fraction(
    target: Tensor, min_value: float | Tensor, max_value: float | Tensor
) -> Tensor:
    """Fraction of targets strictly outside ``[min_value, max_value]``, as a 0-d tensor.

    Does not synchronise with the device: log it with ``.item()`` when convenient. NaN
    targets count as outside.

    Examples:
        >>> import torch
        >>> out_of_support_fraction(torch.tensor([-2.0, 0.0, 0.5, 3.0]), -1.0, 1.0)
        tensor(0.5000)
    """
    inside = (target >= min_value) & (target <= max_value)
    return 1.0 - inside.float().mean()
