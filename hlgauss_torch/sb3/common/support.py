"""The support of a categorical head: defaults, resolution, centres and argument checks."""

from __future__ import annotations

import math
from typing import Any, Literal

import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

from ... import _deprecation
from ..._validation import check_choice
from ...support import bin_centers, check_range, check_real, uniform_centers, uniform_edges

__all__ = [
    "DEFAULT_NUM_BINS",
    "DEFAULT_SIGMA_RATIO",
    "DEFAULT_V_MAX",
    "DEFAULT_V_MIN",
    "Layout",
    "check_algorithm_args",
    "check_centers",
    "check_policy",
    "check_sigma",
    "check_support_args",
    "make_centers",
    "resolve_support",
]

DEFAULT_V_MIN = -10.0
DEFAULT_V_MAX = 10.0
DEFAULT_NUM_BINS = 51
DEFAULT_SIGMA_RATIO = 0.75

#: Where the ``K`` centres lie: ``"histogram"``, the midpoints of ``K`` uniform bins (HL-Gauss);
#: ``"atoms"``, ``K`` uniform points from ``v_min`` to ``v_max`` (Two-Hot, C51).
Layout = Literal["histogram", "atoms"]
_LAYOUTS: tuple[str, ...] = ("histogram", "atoms")


@_deprecation.legacy_arguments(renamed={"head_type": "layout"})
def make_centers(
    v_min: float, v_max: float, num_bins: int, layout: Layout = "histogram"
) -> th.Tensor:
    """Values the ``num_bins`` outputs of a categorical head stand for, shape ``(K,)``.

    Args:
        v_min: Lower end of the support (value units).
        v_max: Upper end of the support (value units), ``> v_min``.
        num_bins: Number of bins ``K >= 2``.
        layout: ``"histogram"`` (default): ``K`` bins with edges
            ``linspace(v_min, v_max, K + 1)``, read out at the bin centres (HL-Gauss, as
            :class:`~hlgauss_torch.HLGaussLoss`); ``"atoms"``: ``K`` atoms
            ``linspace(v_min, v_max, K)`` (Two-Hot, C51).

    Returns:
        A float32 tensor of shape ``(K,)``.

    Examples:
        >>> from hlgauss_torch.sb3 import make_centers
        >>> make_centers(0.0, 1.0, 2, "histogram")
        tensor([0.2500, 0.7500])
        >>> make_centers(0.0, 1.0, 2, "atoms")
        tensor([0., 1.])
    """
    check_choice("layout", layout, _LAYOUTS)
    if layout == "histogram":
        return bin_centers(uniform_edges(v_min, v_max, num_bins))
    return uniform_centers(v_min, v_max, num_bins)


def check_support_args(v_min: float, v_max: float, num_bins: int, layout: str) -> None:
    """Raises for an unknown ``layout`` or a bad range.

    ``ValueError`` for the layout; ``TypeError``/``ValueError`` for the range (see
    :func:`hlgauss_torch.support.check_range`).
    """
    check_choice("layout", layout, _LAYOUTS)
    check_range(v_min, v_max, num_bins)


def resolve_support(
    policy_kwargs: dict[str, Any] | None,
    v_min: float | None,
    v_max: float | None,
    num_bins: int | None,
) -> tuple[dict[str, Any], float, float, int]:
    """Merges top-level support arguments into a copy of ``policy_kwargs`` and validates them.

    A value given both ways must agree. Missing values take the paper's Atari defaults
    (``v_min=-10, v_max=10, num_bins=51``).

    Raises:
        ValueError: On conflicting values, ``v_min >= v_max``, non-finite ends or
            ``num_bins < 2``.
    """
    kwargs = dict(policy_kwargs or {})
    resolved: dict[str, Any] = {}
    defaults = {"v_min": DEFAULT_V_MIN, "v_max": DEFAULT_V_MAX, "num_bins": DEFAULT_NUM_BINS}
    for name, top in (("v_min", v_min), ("v_max", v_max), ("num_bins", num_bins)):
        inner = kwargs.get(name)
        if top is not None and inner is not None and top != inner:
            raise ValueError(
                f"{name} is given twice with different values: {name}={top!r} and "
                f"policy_kwargs[{name!r}]={inner!r}; pass it once"
            )
        value = top if top is not None else inner if inner is not None else defaults[name]
        resolved[name] = value
    try:
        check_range(resolved["v_min"], resolved["v_max"], resolved["num_bins"])
    except (TypeError, ValueError) as e:  # named as the algorithms' arguments are
        raise ValueError(str(e).replace("min_value", "v_min").replace("max_value", "v_max")) from e
    vmin, vmax, k = float(resolved["v_min"]), float(resolved["v_max"]), int(resolved["num_bins"])
    kwargs.update(v_min=vmin, v_max=vmax, num_bins=k)
    return kwargs, vmin, vmax, k


def check_sigma(sigma: float | None, sigma_ratio: float) -> None:
    """Raises ``ValueError`` unless ``sigma`` (if given) and ``sigma_ratio`` are finite and > 0.

    NumPy scalars are accepted; bools and non-numbers raise ``ValueError`` too. The lower bound
    relative to the bin width is checked where the loss is built.
    """
    for name, value in (("sigma", sigma), ("sigma_ratio", sigma_ratio)):
        if value is None:  # sigma defaults to sigma_ratio bin widths
            continue
        try:
            check_real(name, value)
        except TypeError as e:
            raise ValueError(str(e)) from e
        if not (math.isfinite(value) and value > 0):
            unit = " (value units)" if name == "sigma" else ""
            raise ValueError(f"{name} must be a finite number > 0{unit}, got {value}")


def check_algorithm_args(
    algorithm: type[BaseAlgorithm],
    policy: Any,
    policy_kwargs: dict[str, Any] | None,
    v_min: float | None,
    v_max: float | None,
    num_bins: int | None,
    sigma: float | None,
    sigma_ratio: float,
) -> tuple[dict[str, Any], float, float, int]:
    """Checks an algorithm's arguments before SB3 builds its environment (fails fast).

    Returns :func:`resolve_support`'s result.

    Args:
        algorithm: The algorithm's class; a policy class must be (or subclass) its
            ``"MlpPolicy"``.
        policy: The ``policy`` argument: an alias (checked by SB3) or a class.
        policy_kwargs: The ``policy_kwargs`` argument.
        v_min: The ``v_min`` argument.
        v_max: The ``v_max`` argument.
        num_bins: The ``num_bins`` argument.
        sigma: The ``sigma`` argument.
        sigma_ratio: The ``sigma_ratio`` argument.

    Raises:
        ValueError: For a bad ``sigma``/``sigma_ratio`` or support (see
            :func:`check_sigma`, :func:`resolve_support`).
        TypeError: For a policy class that is not the algorithm's ``"MlpPolicy"``.
    """
    check_sigma(sigma, sigma_ratio)
    resolved = resolve_support(policy_kwargs, v_min, v_max, num_bins)
    check_policy(algorithm.__name__, policy, algorithm.policy_aliases["MlpPolicy"], cls=True)
    return resolved


def check_policy(algorithm: str, policy: Any, policy_class: type, cls: bool = False) -> None:
    """Raises ``TypeError`` unless ``policy`` is a ``policy_class`` (or, with ``cls``, a subclass).

    ``load`` skips the constructor's checks (it passes the saved policy class), so the
    algorithms check the policy they built too. With ``cls``, a policy given by its alias
    (a string) passes: SB3 checks those.
    """
    if cls and not isinstance(policy, type):
        return
    if not (issubclass(policy, policy_class) if cls else isinstance(policy, policy_class)):
        name = policy.__name__ if cls else type(policy).__name__
        raise TypeError(f"{algorithm} needs a {policy_class.__name__} (or a subclass), got {name}")


def check_centers(algorithm: str, centers: th.Tensor, loss_centers: th.Tensor) -> None:
    """Raises ``ValueError`` unless a network's centres are those of the algorithm's loss."""
    if centers.shape != loss_centers.shape or not th.allclose(
        centers.to(loss_centers.device), loss_centers
    ):
        raise ValueError(
            f"{algorithm}: the policy's centres do not match the loss's support (v_min, v_max, "
            "num_bins); a custom policy must build them with hlgauss_torch.sb3.make_centers"
        )
