"""Value transforms with numerically exact inverses.

Large or heavy-tailed returns are easier to learn in a squashed space. Each transform here is
an odd, strictly increasing function with an inverse that is accurate to float32 rounding over
the whole real line, including tiny arguments where the textbook closed forms cancel.

They can be used in two ways:

* on the targets: regress ``transform(y)`` on a uniform support and read out
  ``inverse(value)``; or
* to space the bins: ``hlgauss_torch.support.transformed_edges`` maps a uniform grid through
  the inverse so that bins are dense near zero and sparse for large magnitudes.

References:
    Pohlen et al. 2018, "Observe and Look Further: Achieving Consistent Performance on Atari",
    arXiv 1805.11593 (the ``h`` transform). Hafner et al. 2023, "Mastering Diverse Domains
    through World Models", arXiv 2301.04104 (``symlog``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import torch
from torch import Tensor

__all__ = [
    "HTransform",
    "SymlogTransform",
    "ValueTransform",
    "h_inverse",
    "h_transform",
    "symexp",
    "symlog",
]

DEFAULT_H_EPS = 1e-3


def _odd(x: Tensor, f: Callable[[Tensor], Tensor]) -> Tensor:
    """Applies ``f`` to ``|x|`` and restores the sign, keeping the gradient at 0 correct.

    ``sign(x) * f(|x|)`` has a zero gradient at ``x = 0`` under autograd (``sign'`` and
    ``abs'`` are 0 there). Evaluating ``f`` on ``x.clamp(min=0)`` and ``-(-x).clamp(min=0)``
    keeps the one-sided derivative ``f'(0)`` and never evaluates ``f`` outside its domain, so
    no NaN can reach the backward pass through the unused branch of ``where``.
    """
    pos = f(x.clamp(min=0))
    neg = -f((-x).clamp(min=0))
    return torch.where(x >= 0, pos, neg)


def _exact_below_eps(f: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    """``f`` for ``log1p``/``expm1`` on ``v >= 0``, returning ``v`` itself below the dtype's eps.

    There ``f(v) = v`` to rounding, and the vectorised ``log1p`` flushes the smallest
    subnormals to 0; ``v`` is the correctly rounded answer.
    """

    def exact(v: Tensor) -> Tensor:
        tiny = torch.finfo(v.dtype).eps if v.is_floating_point() else 0.0
        return torch.where(v < tiny, v, f(v))

    return exact


_LOG1P = _exact_below_eps(torch.log1p)
_EXPM1 = _exact_below_eps(torch.expm1)


def symlog(x: Tensor) -> Tensor:
    """Symmetric logarithm ``sign(x) * log(1 + |x|)``.

    Args:
        x: Any shape, floating point.

    Returns:
        Tensor of the same shape and dtype: exact for subnormal ``x`` (``symlog(x) = x`` to
        rounding), ``+-inf`` for ``+-inf``. The gradient at 0 is 1.

    Examples:
        >>> import torch
        >>> symlog(torch.tensor([-1.0, 0.0, 1e-6]))
        tensor([-6.9315e-01,  0.0000e+00,  1.0000e-06])
    """
    return _odd(x, _LOG1P)


def symexp(x: Tensor) -> Tensor:
    """Inverse of :func:`symlog`: ``sign(x) * (exp(|x|) - 1)``.

    Examples:
        >>> import torch
        >>> x = torch.tensor([-3.0, 1e-6, 20.0])
        >>> torch.allclose(symexp(symlog(x)), x, rtol=1e-6)
        True
    """
    return _odd(x, _EXPM1)


def _check_eps(eps: float) -> float:
    """``eps`` as a float, or ``ValueError`` unless it is a finite number > 0."""
    value = float(eps)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"eps must be a finite number > 0, got {eps}")
    return value


def _keep_inf(f: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    """``f`` on ``v >= 0`` with ``f(inf) = inf``: the rational forms below are ``inf / inf``.

    ``f`` is evaluated at 0 in place of ``inf``, so no NaN enters the unused branch's gradient.
    """

    def with_inf(v: Tensor) -> Tensor:
        inf = torch.isinf(v)
        return torch.where(inf, v, f(torch.where(inf, 0.0, v)))

    return with_inf


def _h_pos(x: Tensor, eps: float) -> Tensor:
    # sqrt(x + 1) - 1 written as x / (sqrt(x + 1) + 1): no cancellation for small x.
    return x / (torch.sqrt(x + 1.0) + 1.0) + eps * x


def _h_inv_pos(x: Tensor, eps: float) -> Tensor:
    # Solve h(y) = x for y >= 0. With s = sqrt(y + 1): eps*s^2 + s - (1 + eps + x) = 0, so
    # s - 1 = 2x / (sqrt((1 + 2 eps)^2 + 4 eps x) + 1 + 2 eps) (rationalised, exact for small x)
    # and y = s^2 - 1 = (s - 1)(s - 1 + 2).
    a = 1.0 + 2.0 * eps
    s_minus_1 = 2.0 * x / (torch.sqrt(a * a + 4.0 * eps * x) + a)
    return s_minus_1 * (s_minus_1 + 2.0)


def h_transform(x: Tensor, eps: float = DEFAULT_H_EPS) -> Tensor:
    """The value rescaling ``h(x) = sign(x) (sqrt(|x| + 1) - 1) + eps x`` of Pohlen et al. 2018.

    Used by R2D2 and MuZero. Computed without cancellation, so ``h(x) / x`` is accurate for
    tiny ``x``; ``h(+-inf) = +-inf``.

    Args:
        x: Any shape, floating point.
        eps: The linear term's weight (default ``1e-3``, as in the paper); a finite number
            > 0, for the inverse to exist in closed form.

    Examples:
        >>> import torch
        >>> h_transform(torch.tensor([0.0, 3.0]))
        tensor([0.0000, 1.0030])
    """
    eps = _check_eps(eps)
    return _odd(x, _keep_inf(lambda v: _h_pos(v, eps)))


def h_inverse(x: Tensor, eps: float = DEFAULT_H_EPS) -> Tensor:
    """Exact inverse of :func:`h_transform`.

    The closed form usually quoted, ``sign(x) (((sqrt(1 + 4 eps (|x| + 1 + eps)) - 1) /
    (2 eps))^2 - 1)``, subtracts two numbers close to 1 and loses all precision for small
    ``|x|`` in float32 (a 60x relative error at ``|x| = 1e-6``). This form is rationalised and
    keeps the relative error at float32 rounding everywhere; ``h^-1(+-inf) = +-inf``.

    Examples:
        >>> import torch
        >>> x = torch.tensor([-1e6, -1e-6, 0.0, 1e-6, 42.0])
        >>> torch.allclose(h_inverse(h_transform(x)), x, rtol=1e-6, atol=0)
        True
    """
    eps = _check_eps(eps)
    return _odd(x, _keep_inf(lambda v: _h_inv_pos(v, eps)))


class ValueTransform(Protocol):
    """A strictly increasing map with an inverse, e.g. :class:`SymlogTransform`.

    Anything with ``forward`` and ``inverse`` methods fits, e.g. for
    :func:`hlgauss_torch.support.transformed_edges`.

    Examples:
        >>> import torch
        >>> class Cube:
        ...     def forward(self, x): return torch.sign(x) * x.abs() ** (1 / 3)
        ...     def inverse(self, x): return x**3
        >>> from hlgauss_torch.support import transformed_edges
        >>> transformed_edges(-8.0, 8.0, 4, Cube())
        tensor([-8., -1.,  0.,  1.,  8.])
    """

    def forward(self, x: Tensor) -> Tensor:
        """Maps values into the transformed space."""
        ...

    def inverse(self, x: Tensor) -> Tensor:
        """Maps transformed values back."""
        ...


class SymlogTransform:
    """:func:`symlog` / :func:`symexp` as a pair (``forward`` / ``inverse``).

    Examples:
        >>> import torch
        >>> t = SymlogTransform()
        >>> t.inverse(t.forward(torch.tensor([-100.0, 0.5])))
        tensor([-100.0000,    0.5000])
    """

    def forward(self, x: Tensor) -> Tensor:
        """Applies :func:`symlog`."""
        return symlog(x)

    def inverse(self, x: Tensor) -> Tensor:
        """Applies :func:`symexp`."""
        return symexp(x)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SymlogTransform)

    def __hash__(self) -> int:
        return hash("SymlogTransform")

    def __repr__(self) -> str:
        return "SymlogTransform()"


class HTransform:
    """:func:`h_transform` / :func:`h_inverse` as a pair, with a fixed ``eps``.

    Examples:
        >>> import torch
        >>> t = HTransform(eps=1e-3)
        >>> t.inverse(t.forward(torch.tensor([-1e4, 1e-6])))
        tensor([-1.0000e+04,  1.0000e-06])
    """

    def __init__(self, eps: float = DEFAULT_H_EPS) -> None:
        self.eps = _check_eps(eps)

    def forward(self, x: Tensor) -> Tensor:
        """Applies :func:`h_transform`."""
        return h_transform(x, self.eps)

    def inverse(self, x: Tensor) -> Tensor:
        """Applies :func:`h_inverse`."""
        return h_inverse(x, self.eps)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, HTransform) and other.eps == self.eps

    def __hash__(self) -> int:
        return hash(("HTransform", self.eps))

    def __repr__(self) -> str:
        return f"HTransform(eps={self.eps})"
