"""Helpers shared by :mod:`hlgauss_torch.sb3.dqn` and :mod:`hlgauss_torch.sb3.ppo`."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym

from ..support import check_range

__all__ = ["maybe_register_minatar", "register_minatar_envs", "resolve_support"]

DEFAULT_V_MIN = -10.0
DEFAULT_V_MAX = 10.0
DEFAULT_NUM_BINS = 51
DEFAULT_SIGMA_RATIO = 0.75


def register_minatar_envs() -> bool:
    """Registers MinAtar's gymnasium environments (``"MinAtar/Breakout-v1"``, ...) if needed.

    ``import minatar`` does not register them; this calls ``minatar.gym.register_envs()``
    once. ``HLGaussDQN`` and ``HLGaussPPO`` call it when given an environment id starting
    with ``"MinAtar/"``, so ``HLGaussDQN("CnnPolicy", "MinAtar/Breakout-v1")`` works as is.

    Returns:
        Whether the environments are registered (``False`` if ``minatar`` is not installed).

    Examples:
        >>> import gymnasium as gym
        >>> from hlgauss_torch.sb3 import register_minatar_envs
        >>> registered = register_minatar_envs()  # False, and a no-op, without minatar
        >>> registered == ("MinAtar/Breakout-v1" in gym.registry)
        True
        >>> if registered:
        ...     env = gym.make("MinAtar/Breakout-v1")
        ...     assert env.observation_space.shape == (10, 10, 4)  # channels-last bool grid
    """
    if "MinAtar/Breakout-v1" in gym.registry:
        return True
    try:
        from minatar.gym import register_envs
    except ImportError:
        return False
    register_envs()
    return True


def maybe_register_minatar(env: Any) -> None:
    """Registers MinAtar's environments when ``env`` is a ``"MinAtar/..."`` id."""
    if isinstance(env, str) and env.startswith("MinAtar/"):
        register_minatar_envs()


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
    except TypeError as e:
        raise ValueError(str(e)) from e
    vmin, vmax, k = float(resolved["v_min"]), float(resolved["v_max"]), int(resolved["num_bins"])
    kwargs.update(v_min=vmin, v_max=vmax, num_bins=k)
    return kwargs, vmin, vmax, k


def check_sigma(sigma: float | None, sigma_ratio: float) -> None:
    """Raises ``ValueError`` unless ``sigma`` (if given) and ``sigma_ratio`` are finite and > 0."""
    if sigma is not None and not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a finite number > 0 (value units), got {sigma}")
    if not (math.isfinite(sigma_ratio) and sigma_ratio > 0):
        raise ValueError(f"sigma_ratio must be a finite number > 0, got {sigma_ratio}")
