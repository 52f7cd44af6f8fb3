"""Targets outside the support: the rate-limited warning and the statistics it needs."""

from __future__ import annotations

import math
import sys
import warnings
from collections.abc import Sequence
from decimal import ROUND_CEILING, ROUND_FLOOR, Decimal
from typing import Any

import torch as th
from stable_baselines3.common.logger import Logger

__all__ = [
    "OUT_OF_SUPPORT_WARN_FRACTION",
    "OutOfSupportMonitor",
    "OutOfSupportWarning",
    "suggest_support",
    "target_range_stats",
]

#: share of one ``train()`` call's targets outside the support above which a model warns
OUT_OF_SUPPORT_WARN_FRACTION = 0.01


class OutOfSupportWarning(UserWarning):
    """More than 1 % of one ``train()`` call's targets lay outside ``[v_min, v_max]``.

    Such targets are clipped into the support, so the value estimates cannot leave it.
    ``HLGaussDQN``, ``HLGaussPPO`` and ``HLGaussSAC`` warn (and write the message to their SB3
    logger) with the range of the targets and a suggested support, for each model on its
    first such call and then on its 10th, 100th, 1000th, ... Silence it with
    ``warnings.simplefilter("ignore", OutOfSupportWarning)``.

    Examples:
        >>> import warnings
        >>> from hlgauss_torch.sb3 import OutOfSupportWarning
        >>> issubclass(OutOfSupportWarning, UserWarning)
        True
        >>> with warnings.catch_warnings():  # a model trained in here does not warn
        ...     warnings.simplefilter("ignore", OutOfSupportWarning)
    """


def target_range_stats(
    targets: th.Tensor,
    rewards: th.Tensor,
    discounts: th.Tensor | float,
    v_min: float,
    v_max: float,
) -> th.Tensor:
    """What :class:`OutOfSupportMonitor` needs of a ``train()`` call, as one tensor (no sync).

    The return bound of a sample is ``r / (1 - discount)``, the value of receiving its reward
    forever (``r`` itself where the discount is 1); over samples and with 0 included it is
    :func:`hlgauss_torch.support.return_range` of the rewards seen. Unlike the targets, which
    bootstrap from values held inside the support, it is not limited by the support.

    Args:
        targets: The regression targets, any shape.
        rewards: Per-sample rewards (n-step sums for n-step returns), any shape.
        discounts: Per-sample discounts broadcastable to ``rewards``, or one float.
        v_min: Lower end of the support.
        v_max: Upper end of the support.

    Returns:
        A float32 tensor ``[fraction outside, target min, target max, return-bound min,
        return-bound max]`` on the targets' device. Non-finite targets (from a NaN or infinite
        reward) count as outside; the ranges are those of the finite values (``(inf, -inf)``
        where there are none).
    """
    targets = targets.detach().float()
    rewards = rewards.detach().float()
    if isinstance(discounts, th.Tensor):
        denominator = 1.0 - discounts.detach().float()
    else:
        denominator = th.full_like(rewards, 1.0 - float(discounts))
    bound = th.where(denominator > 0, rewards / denominator, rewards)
    t_min, t_max = _finite_range(targets)
    b_min, b_max = _finite_range(bound)
    # 0 joins the bounds only where there are some: none stay (inf, -inf), not (0, 0)
    b_min = th.where(b_min.isfinite(), b_min.clamp(max=0.0), b_min)
    b_max = th.where(b_max.isfinite(), b_max.clamp(min=0.0), b_max)
    oos = 1.0 - ((targets >= v_min) & (targets <= v_max)).float().mean()
    return th.stack((oos, t_min, t_max, b_min, b_max))


def _finite_range(values: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """``(min, max)`` of the finite entries of ``values``; ``(inf, -inf)`` if there are none."""
    finite = values.isfinite()
    low = th.where(finite, values, math.inf).amin()
    high = th.where(finite, values, -math.inf).amax()
    return low, high


def _round_outwards(value: float, up: bool) -> float:
    """``value`` rounded away from the inside of a range to two significant digits.

    Computed in decimal arithmetic on the shortest decimal that reads back as ``value`` (so
    0.034 stays 0.034), so subnormal and huge values round too.
    """
    if value == 0:
        return value
    exact = Decimal(repr(value))
    step = Decimal(1).scaleb(exact.adjusted() - 1)  # a unit of the second significant digit
    return float(exact.quantize(step, rounding=ROUND_CEILING if up else ROUND_FLOOR))


def suggest_support(low: float, high: float) -> tuple[float, float]:
    """A round support ``(v_min, v_max)`` that contains ``[low, high]`` and 0.

    Both ends are rounded outwards to two significant digits. The support is never empty:
    where ``low`` and ``high`` are both 0 it is ``(-1, 1)``.

    Raises:
        ValueError: If ``low`` or ``high`` is not finite, or ``low > high``.

    Examples:
        >>> from hlgauss_torch.sb3.common import suggest_support
        >>> suggest_support(0.98, 99.3)  # CartPole's returns at gamma=0.99
        (0.0, 100.0)
        >>> suggest_support(-1627.3, -0.4)  # Pendulum's
        (-1700.0, 0.0)
        >>> suggest_support(0.0, 0.0)
        (-1.0, 1.0)
    """
    for name, value in (("low", low), ("high", high)):
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}: pass the finite range seen")
    if low > high:
        raise ValueError(f"low must be <= high, got low={low}, high={high}")
    v_min = _round_outwards(min(float(low), 0.0), up=False)
    v_max = _round_outwards(max(float(high), 0.0), up=True)
    if v_min == v_max:  # both 0: a support must have a width
        return -1.0, 1.0
    return v_min, v_max


class OutOfSupportMonitor:
    """Warns, rate-limited per model, when a ``train()`` call clipped many of its targets.

    Each model holds one (rebuilt on ``load``). :meth:`update` takes the host values of
    :func:`target_range_stats` once per ``train()`` call and keeps the range of the targets
    and of the return bounds seen so far. When more than
    :data:`OUT_OF_SUPPORT_WARN_FRACTION` of a call's targets lay outside the support it
    counts the call and, on the 1st, 10th, 100th, ... such call of this model, emits an
    :class:`OutOfSupportWarning` and writes the message to the SB3 logger.

    Args:
        algorithm: The model's class name, for the message.
        targets: What the targets are, for the message (e.g. ``"TD targets"``).
        v_min: Lower end of the model's support.
        v_max: Upper end of the model's support.

    Examples:
        >>> import warnings
        >>> from hlgauss_torch.sb3.common import OutOfSupportMonitor
        >>> monitor = OutOfSupportMonitor("HLGaussDQN", "TD targets", -10.0, 10.0)
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     message = monitor.update([0.4, 0.9, 10.9, 0.0, 100.0], num_timesteps=1280)
        >>> print(message[:55])
        HLGaussDQN: 40.0% of the TD targets of the last train()
        >>> [w.category.__name__ for w in caught]
        ['OutOfSupportWarning']
        >>> monitor.suggested_support
        (0.0, 100.0)
        >>> monitor.update([0.4, 0.9, 10.9, 0.0, 100.0], num_timesteps=1536) is None  # the 2nd
        True
    """

    def __init__(self, algorithm: str, targets: str, v_min: float, v_max: float) -> None:
        self.algorithm = algorithm
        self.targets = targets
        self.v_min = float(v_min)
        self.v_max = float(v_max)
        self.offending_calls = 0
        self.target_range = (math.inf, -math.inf)
        self.return_bounds = (math.inf, -math.inf)
        # Python's own "once per location and text" registry, kept per model: two models
        # with the same message both warn (the rate limit above is what limits them)
        self._registry: dict[Any, Any] = {}

    @property
    def suggested_support(self) -> tuple[float, float]:
        """A round ``(v_min, v_max)`` covering the targets and return bounds seen so far.

        Raises:
            RuntimeError: Before the first :meth:`update` with a finite target or return
                bound.
        """
        if not self._recorded():
            raise RuntimeError(
                f"{self.algorithm} has not recorded any finite {self.targets} yet: train the "
                "model (learn()) on finite rewards before reading its suggested support"
            )
        low = min(v for v in (*self.target_range[:1], *self.return_bounds[:1]) if v < math.inf)
        high = max(v for v in (*self.target_range[1:], *self.return_bounds[1:]) if v > -math.inf)
        return suggest_support(low, high)

    def update(
        self, stats: Sequence[float], num_timesteps: int, logger: Logger | None = None
    ) -> str | None:
        """Records one ``train()`` call; returns the warning's message if it warned.

        Args:
            stats: The host values of :func:`target_range_stats` for the call.
            num_timesteps: The model's environment steps so far, for the message.
            logger: The model's SB3 logger, which gets the message too.
        """
        fraction, t_min, t_max, b_min, b_max = (float(v) for v in stats)
        if math.isfinite(t_min) and math.isfinite(t_max):
            self.target_range = (min(self.target_range[0], t_min), max(self.target_range[1], t_max))
        if math.isfinite(b_min) and math.isfinite(b_max):
            self.return_bounds = (
                min(self.return_bounds[0], b_min),
                max(self.return_bounds[1], b_max),
            )
        if not fraction > OUT_OF_SUPPORT_WARN_FRACTION:
            return None
        self.offending_calls += 1
        if str(self.offending_calls).rstrip("0") != "1":  # warns on the 1st, 10th, 100th, ...
            return None
        message = self._message(fraction, num_timesteps)
        caller = sys._getframe(1)  # the model's train() ...
        caller = caller.f_back or caller  # ... and what called it: SB3's learn loop
        warnings.warn_explicit(
            message,
            OutOfSupportWarning,
            caller.f_code.co_filename,
            caller.f_lineno,
            module=caller.f_globals.get("__name__"),
            registry=self._registry,
            module_globals=caller.f_globals,
        )
        if logger is not None:
            logger.warn(message)
        return message

    def _recorded(self) -> bool:
        """Whether any finite target or return bound has been recorded."""
        return math.isfinite(self.target_range[0]) or math.isfinite(self.return_bounds[0])

    def _message(self, fraction: float, num_timesteps: int) -> str:
        head = (
            f"{self.algorithm}: {fraction:.1%} of the {self.targets} of the last train() call "
            f"(at {num_timesteps} environment steps) lay outside the support [v_min, v_max] = "
            f"[{self.v_min:g}, {self.v_max:g}]"
        )
        tail = (
            "Warned for the 1st, 10th, 100th, ... such call; silence it with "
            "warnings.simplefilter('ignore', hlgauss_torch.sb3.OutOfSupportWarning)."
        )
        if not self._recorded():
            return (
                f"{head} or were not finite; none of the {self.targets} or rewards seen so far "
                "is finite (NaN or infinite: check the environment's rewards), so no support "
                f"can be suggested. {tail}"
            )
        v_min, v_max = self.suggested_support
        # "+ 0.0" prints -0.0 (e.g. a reward of -False) as 0
        seen = f"[{self.target_range[0] + 0.0:.4g}, {self.target_range[1] + 0.0:.4g}]"
        bounds = f"[{self.return_bounds[0] + 0.0:.4g}, {self.return_bounds[1] + 0.0:.4g}]"
        return (
            f"{head}; they are clipped into it, so the value estimates cannot leave it. The "
            f"finite {self.targets} seen so far span {seen} (they bootstrap from values held "
            f"inside the support) and the rewards seen bound the returns to {bounds}. "
            f"Suggested: v_min={v_min:g}, v_max={v_max:g} (or the range that "
            "hlgauss_torch.support.return_range gives for the rewards' bounds). " + tail
        )
