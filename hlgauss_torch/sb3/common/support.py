"""The support of an algorithm's categorical critic: its arguments, its loss, its networks.

An algorithm resolves ``v_min``, ``v_max`` and ``num_bins`` (given to it or, rl-zoo3 style, in
``policy_kwargs``) and builds its loss with :func:`make_loss`, which validates them once. The
loss owns the support (``loss.support``, a :class:`~hlgauss_torch.Support`): the algorithm hands
it to the policy it builds, whose heads share it, and checks that networks it loads were
trained on the same support.
"""

from __future__ import annotations

import math
from typing import Any, Literal, cast

import numpy as np
import torch as th
from stable_baselines3.common.save_util import load_from_zip_file
from torch import nn

from ..._validation import check_choice
from ...growth import SupportGrower, SupportGrowth, grow_support, support_from_rewards
from ...heads import CategoricalHead
from ...losses import C51Loss, HLGaussLoss, TwoHotLoss
from ...support import Support
from .out_of_support import OUT_OF_SUPPORT_WARN_FRACTION, OutOfSupportMonitor

__all__ = [
    "CATEGORICAL_LOSSES",
    "DEFAULT_MAX_BINS_FACTOR",
    "DEFAULT_NUM_BINS",
    "DEFAULT_SIGMA_RATIO",
    "DEFAULT_V_MAX",
    "DEFAULT_V_MIN",
    "LOSSES",
    "CategoricalAlgorithm",
    "DQNLoss",
    "check_policy",
    "make_loss",
    "resolve_support",
]

DEFAULT_V_MIN = -10.0
DEFAULT_V_MAX = 10.0
DEFAULT_NUM_BINS = 51
DEFAULT_SIGMA_RATIO = 0.75
#: Without ``max_bins``, an automatic support grows to at most this many times its bins.
DEFAULT_MAX_BINS_FACTOR = 5

#: The losses of ``HLGaussDQN``: three cross-entropies on a categorical Q-network, then the
#: switch's off position, SB3's DQN (``"huber"``) and the paper's regression baseline
#: (``"mse"``), both on SB3's scalar Q-network.
DQNLoss = Literal["hl_gauss", "two_hot", "c51", "mse", "huber"]
LOSSES: tuple[str, ...] = ("hl_gauss", "two_hot", "c51", "mse", "huber")
#: The losses trained on a categorical network, each with its own support.
CATEGORICAL_LOSSES: tuple[str, ...] = ("hl_gauss", "two_hot", "c51")

_SUPPORT_KEYS = ("v_min", "v_max", "num_bins")
_CATEGORICAL = (HLGaussLoss, TwoHotLoss, C51Loss)


def resolve_support(
    policy_kwargs: dict[str, Any] | None,
    v_min: float | None,
    v_max: float | None,
    num_bins: int | None,
) -> tuple[dict[str, Any], Any, Any, Any]:
    """Moves the support arguments out of ``policy_kwargs`` (rl-zoo3 style) and fills defaults.

    Returns a copy of ``policy_kwargs`` without ``v_min``, ``v_max`` and ``num_bins``, and
    those three values: the one given (as an argument or in ``policy_kwargs``) or the paper's
    Atari default (``-10, 10, 51``). They are validated where the loss is built
    (:func:`make_loss`).

    Raises:
        ValueError: For a value given both ways with two different values, or
            ``policy_kwargs["centers"]`` (the algorithm passes its loss's centres).

    Examples:
        >>> resolve_support({"net_arch": [64], "v_max": 100.0}, 0.0, None, None)
        ({'net_arch': [64]}, 0.0, 100.0, 51)
    """
    kwargs = dict(policy_kwargs or {})
    if "centers" in kwargs:
        raise ValueError(
            "policy_kwargs['centers'] is set by the algorithm from its loss: give the support "
            "as v_min, v_max and num_bins instead"
        )
    defaults = {"v_min": DEFAULT_V_MIN, "v_max": DEFAULT_V_MAX, "num_bins": DEFAULT_NUM_BINS}
    values = []
    for name, top in zip(_SUPPORT_KEYS, (v_min, v_max, num_bins)):
        inner = kwargs.pop(name, None)
        if top is not None and inner is not None and top != inner:
            raise ValueError(
                f"{name} is given twice with different values: {name}={top!r} and "
                f"policy_kwargs[{name!r}]={inner!r}; pass it once"
            )
        values.append(top if top is not None else inner if inner is not None else defaults[name])
    return kwargs, values[0], values[1], values[2]


def support_is_automatic(
    policy_kwargs: dict[str, Any] | None, v_min: float | None, v_max: float | None
) -> bool:
    """Whether neither ``v_min`` nor ``v_max`` is given (as an argument or in ``policy_kwargs``).

    Examples:
        >>> support_is_automatic({"net_arch": [64]}, None, None)
        True
        >>> support_is_automatic({"v_max": 100.0}, None, None)
        False
    """
    kwargs = policy_kwargs or {}
    return v_min is None and v_max is None and "v_min" not in kwargs and "v_max" not in kwargs


def make_loss(
    loss: str,
    v_min: float,
    v_max: float,
    num_bins: int,
    sigma: float | None = None,
    sigma_ratio: float = DEFAULT_SIGMA_RATIO,
    **loss_kwargs: Any,
) -> nn.Module | None:
    """The loss module ``loss`` names, on ``num_bins`` bins from ``v_min`` to ``v_max``.

    :class:`~hlgauss_torch.HLGaussLoss` (``sigma``, ``sigma_ratio``),
    :class:`~hlgauss_torch.TwoHotLoss` or :class:`~hlgauss_torch.C51Loss`; ``None`` for the
    scalar losses ``"mse"`` and ``"huber"``. This is where an algorithm's support is
    validated. ``loss_kwargs`` go to the loss (e.g. ``reduction``). Inside training the
    targets come from the networks, so the losses' NaN check (a device sync per call) is off:
    a NaN target gives a NaN loss, which SB3 logs.

    Raises:
        ValueError: For an unknown ``loss`` (naming the choices), ``v_min >= v_max``,
            non-finite ends, ``num_bins < 2`` or a non-positive ``sigma``/``sigma_ratio``.
        TypeError: For ends or ``num_bins`` that are not numbers.

    Examples:
        >>> loss = make_loss("two_hot", 0.0, 100.0, 51)
        >>> type(loss).__name__, loss.centers.shape
        ('TwoHotLoss', torch.Size([51]))
        >>> make_loss("huber", 0.0, 100.0, 51) is None
        True
    """
    check_choice("loss", loss, LOSSES)
    if loss not in CATEGORICAL_LOSSES:
        return None
    try:
        if loss == "hl_gauss":
            return HLGaussLoss(
                v_min,
                v_max,
                num_bins,
                sigma=sigma,
                sigma_ratio=sigma_ratio,
                validate_args=False,
                **loss_kwargs,
            )
        if loss == "two_hot":
            return TwoHotLoss(v_min, v_max, num_bins, validate_args=False, **loss_kwargs)
        return C51Loss(v_min, v_max, num_bins, **loss_kwargs)
    except (TypeError, ValueError) as e:  # named as the algorithms' arguments are
        message = str(e).replace("min_value", "v_min").replace("max_value", "v_max")
        raise type(e)(message) from e


def check_policy(algorithm: str, policy: Any, policy_class: type) -> None:
    """Raises ``TypeError`` unless ``policy`` is ``policy_class``, a subclass or an instance.

    Examples:
        >>> check_policy("HLGaussDQN", bool, int)
        >>> check_policy("HLGaussDQN", 1.0, int)
        Traceback (most recent call last):
        ...
        TypeError: HLGaussDQN needs a int (or a subclass), got float
    """
    ok = issubclass(policy, policy_class) if isinstance(policy, type) else None
    if ok is None:
        ok = isinstance(policy, policy_class)
    if not ok:
        name = policy.__name__ if isinstance(policy, type) else type(policy).__name__
        raise TypeError(f"{algorithm} needs a {policy_class.__name__} (or a subclass), got {name}")


class CategoricalAlgorithm:
    """What ``HLGaussDQN``, ``HLGaussPPO`` and ``HLGaussSAC`` share about their support.

    ``_setup_model`` builds the loss from the saved hyper-parameters (:meth:`_make_loss`),
    then the policy on the loss's support (the one place it reaches the networks), then the
    out-of-support record. :meth:`set_parameters` (which ``load`` calls) refuses
    networks saved on another support.

    Without ``v_min`` and ``v_max`` (``auto_support``), the model keeps its support itself:
    from the environment's ``reward_range`` where it is finite (at construction), else from
    the rewards of the first rollout (at the first ``train()`` call), it sets ``num_bins``
    bins over the return bounds padded by 5 HL-Gauss sigmas
    (:func:`~hlgauss_torch.growth.support_from_rewards`); then, whenever more than 1 % of a
    ``train()`` call's targets lie outside the support, it grows the support exactly
    (:meth:`grow_support`: bins of the same width, no prediction changed) to cover them with
    4 bins to spare, up to ``max_bins`` bins, past which the targets are clipped and
    :class:`~hlgauss_torch.sb3.OutOfSupportWarning` warns as for an explicit support.
    ``v_min``, ``v_max`` and ``num_bins`` always hold the current support, and
    ``support_history`` each change: ``(num_timesteps, v_min, v_max, num_bins)``. Both are
    saved, so a model loads on the support it grew to.
    """

    loss: str
    v_min: float
    v_max: float
    num_bins: int
    sigma: float | None
    sigma_ratio: float
    policy: nn.Module
    policy_kwargs: dict[str, Any]
    auto_support: bool
    max_bins: int
    support_history: list[tuple[int, float, float, int]]
    _support_values: list[float] | None
    _loss_fn: nn.Module | None
    _out_of_support: OutOfSupportMonitor
    #: what the monitor calls the targets, e.g. ``"TD targets"``
    _targets_name = "targets"

    def _init_support(self, auto: bool, max_bins: int | None) -> None:
        """Records whether the model keeps its support itself, and the cap of its growth.

        Raises:
            ValueError: For a ``max_bins`` below ``num_bins``.
            TypeError: For a ``max_bins`` that is not an integer.
        """
        self.auto_support = bool(auto) and self.loss in CATEGORICAL_LOSSES
        if max_bins is None:
            max_bins = DEFAULT_MAX_BINS_FACTOR * int(self.num_bins)
        SupportGrower(max_bins).check(int(self.num_bins))
        self.max_bins = int(max_bins)
        self.support_history = []
        self._support_values = None  # the exact bins once they differ from linspace's

    def _make_loss(self) -> nn.Module | None:
        """The algorithm's loss on its support (:func:`make_loss`)."""
        return make_loss(
            self.loss, self.v_min, self.v_max, self.num_bins, self.sigma, self.sigma_ratio
        )

    def _loss_on_support(self) -> nn.Module | None:
        """:meth:`_make_loss`, on the exact bins the support grew to (saved with the model)."""
        loss = self._make_loss()
        values = getattr(self, "_support_values", None)
        if isinstance(loss, _CATEGORICAL) and values is not None:
            support = loss.support
            loss.support = Support(th.tensor(values, dtype=support.dtype), support.kind)
        return loss

    def _categorical_loss(self) -> HLGaussLoss | TwoHotLoss | C51Loss:
        """The loss, for the categorical losses (which have a support)."""
        loss = self._loss_fn
        if not isinstance(loss, _CATEGORICAL):
            raise ValueError(f"loss={self.loss!r} trains no categorical head: it has no support")
        return loss

    def _setup_model(self) -> None:
        # load() passes the saved policy class: checked here, not only in __init__
        policy_class = self.policy_aliases["MlpPolicy"]  # type: ignore[attr-defined]
        check_policy(type(self).__name__, self.policy_class, policy_class)  # type: ignore[attr-defined]
        self._loss_fn = self._loss_on_support()
        kwargs = self.policy_kwargs
        if self._loss_fn is not None:
            # the policy's heads get the loss's support itself (validated once, by the loss);
            # it is not saved among the policy_kwargs
            self.policy_kwargs = {**kwargs, "centers": self._loss_fn.support}
        try:
            super()._setup_model()  # type: ignore[misc]
        finally:
            self.policy_kwargs = kwargs
        if self._loss_fn is not None:
            self._loss_fn = self._loss_fn.to(self.device)  # type: ignore[attr-defined]
        self._out_of_support = OutOfSupportMonitor(
            type(self).__name__, self._targets_name, self.v_min, self.v_max
        )
        # a saved history comes back from JSON as lists
        self.support_history = [
            (int(t), float(lo), float(hi), int(k)) for t, lo, hi, k in self.support_history
        ]
        if self.auto_support and not self.support_history:
            bounds = self._env_reward_range()
            if bounds is not None:
                self._set_initial_support(*bounds)

    # ---- the support: picked, grown, logged ----------------------------------------------

    def _support_parts(
        self,
    ) -> tuple[CategoricalHead, list[nn.Module], list[th.optim.Optimizer]]:
        """The head that grows, the modules that follow it and the optimizers holding it."""
        raise NotImplementedError

    def _support_heads(self) -> list[CategoricalHead]:
        head, copies, _ = self._support_parts()
        return [head, *(m for m in copies if isinstance(m, CategoricalHead))]

    def _env_reward_range(self) -> tuple[float, float] | None:
        """The environment's ``reward_range`` if it has one with finite bounds."""
        env = getattr(self, "env", None)
        if env is None:
            return None
        try:  # has_attr first: a SubprocVecEnv worker asked for a missing attribute dies
            if not env.has_attr("reward_range"):
                return None
            ranges = env.get_attr("reward_range")
        except AttributeError:
            return None
        try:
            low = min(float(r[0]) for r in ranges)
            high = max(float(r[1]) for r in ranges)
        except (TypeError, ValueError, IndexError):
            return None
        if not (math.isfinite(low) and math.isfinite(high)) or low > high:
            return None
        return low, high

    def _set_initial_support(self, reward_min: float, reward_max: float) -> None:
        """Puts the support on the padded return bounds of rewards in the given range."""
        gamma = float(self.gamma)  # type: ignore[attr-defined]
        v_min, v_max = support_from_rewards(
            reward_min, reward_max, gamma, int(self.num_bins), sigma_ratio=self.sigma_ratio
        )
        self.v_min, self.v_max = v_min, v_max
        self._support_values = None
        self._loss_fn = cast(nn.Module, self._loss_on_support()).to(self.device)  # type: ignore[attr-defined]
        support = self._categorical_loss().support
        for head in self._support_heads():
            head.support = support
        # the exact bins, saved with the model: v_min/v_max read back from the support are
        # rounded to its float32 buffers, and a loss rebuilt from them would differ in the
        # last bits from the heads it is loaded with
        self._support_values = support.values.tolist()
        self._support_changed()

    def _pick_support(self, rewards: np.ndarray) -> None:
        """At the first ``train()`` call of an automatic support: from the rewards seen."""
        if not self.auto_support or self.support_history:
            return
        finite = rewards[np.isfinite(rewards)]
        if finite.size:
            self._set_initial_support(float(finite.min()), float(finite.max()))

    def grow_support(self, below: int = 0, above: int = 0, *, logits: Any = None) -> SupportGrowth:
        """Adds ``below`` / ``above`` bins of the support's width, changing no prediction.

        The loss, the online and target heads and the optimizer's state grow together
        (:func:`hlgauss_torch.grow_support`); ``v_min``, ``v_max``, ``num_bins`` and
        ``support_history`` record it, so the model saves and loads on the grown support.

        Args:
            below: Bins to add under ``v_min``.
            above: Bins to add over ``v_max``.
            logits: Reference logits of inputs the networks see (see
                :func:`hlgauss_torch.grow_support`); by default the heads' biases.

        Examples:
            >>> from hlgauss_torch.sb3 import HLGaussDQN
            >>> model = HLGaussDQN("MlpPolicy", "CartPole-v1", v_min=0.0, v_max=100.0)
            >>> model.grow_support(above=10).num_bins, model.v_max
            (61, 119.6078...)
        """
        loss = self._categorical_loss()
        head, copies, optimizers = self._support_parts()
        growth = grow_support(
            loss,
            head,
            below=below,
            above=above,
            optimizers=optimizers,
            copies=copies,
            logits=logits,
        )
        if growth.below or growth.above:
            self._support_values = loss.support.values.tolist()
            self._support_changed()
        return growth

    def _support_changed(self) -> None:
        """Records the loss's support as the model's ``v_min``, ``v_max`` and ``num_bins``."""
        support = self._categorical_loss().support
        self.v_min, self.v_max = support.min_value, support.max_value
        self.num_bins = support.num_bins
        self._out_of_support.v_min, self._out_of_support.v_max = self.v_min, self.v_max
        self.support_history.append(
            (int(self.num_timesteps), self.v_min, self.v_max, self.num_bins)  # type: ignore[attr-defined]
        )

    def _grow_to(self, stats: list[float], logits: Any) -> list[float]:
        """Grows an automatic support to cover a ``train()`` call's targets.

        Returns the statistics for the monitor: the fraction outside is 0 where the grown
        support covers the targets (nothing was clipped that stays clipped).

        Args:
            stats: :func:`~hlgauss_torch.sb3.common.target_range_stats`'s host values.
            logits: A callable returning reference logits (called only to grow).
        """
        fraction, low, high = stats[0], stats[1], stats[2]
        if not (self.auto_support and fraction > OUT_OF_SUPPORT_WARN_FRACTION):
            return stats
        if not (math.isfinite(low) and math.isfinite(high)):
            return stats
        grower = SupportGrower(self.max_bins)
        loss = self._categorical_loss()
        head, copies, optimizers = self._support_parts()
        growth = grower.update(
            loss,
            head,
            fraction=fraction,
            low=low,
            high=high,
            optimizers=optimizers,
            copies=copies,
            logits=logits(),
        )
        if growth is not None:
            self._support_values = loss.support.values.tolist()
            self._support_changed()
        if self.v_min <= low and high <= self.v_max:
            return [0.0, *stats[1:]]
        return stats

    def _record_support(self) -> None:
        """Logs ``train/support_min``, ``train/support_max`` and ``train/support_bins``."""
        logger = self.logger  # type: ignore[attr-defined]
        logger.record("train/support_min", self.v_min)
        logger.record("train/support_max", self.v_max)
        logger.record("train/support_bins", self.num_bins)

    @property
    def out_of_support(self) -> OutOfSupportMonitor | None:
        """What this model's ``train()`` calls saw of their targets against the support.

        The record since the model was built or loaded: ``offending_calls`` (``train()``
        calls with more than 1 % of their targets outside ``[v_min, v_max]``, the ones
        :class:`~hlgauss_torch.sb3.OutOfSupportWarning` counts), ``target_range`` (the finite
        targets' ``(min, max)`` before clipping), ``return_bounds`` (the return bounds of the
        rewards seen) and ``suggested_support`` (a round ``(v_min, v_max)`` covering both).
        ``None`` for a loss that does not clip its targets (DQN's ``"mse"`` and ``"huber"``).

        Examples:
            >>> from hlgauss_torch.sb3 import HLGaussDQN
            >>> model = HLGaussDQN("MlpPolicy", "CartPole-v1", learning_starts=64,
            ...                    train_freq=16, seed=0).learn(256)
            >>> model.out_of_support.offending_calls >= 0
            True
            >>> HLGaussDQN("MlpPolicy", "CartPole-v1", loss="mse").out_of_support is None
            True
        """
        return self._out_of_support if self._loss_fn is not None else None

    def set_parameters(
        self,
        load_path_or_dict: Any,
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """SB3's ``set_parameters``, refusing networks saved on another support.

        Raises:
            RuntimeError: If a categorical head's saved support differs from the one this
                model's loss, ``v_min``, ``v_max`` and ``num_bins`` give (the error PyTorch
                raises for a state dict that does not fit, which SB3's ``load`` passes on).
        """
        if isinstance(load_path_or_dict, dict):
            params = load_path_or_dict
        else:
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device)
        self._check_saved_support(params.get("policy", {}))
        super().set_parameters(params, exact_match, device)  # type: ignore[misc]

    def _check_saved_support(self, state_dict: dict[str, th.Tensor]) -> None:
        """Raises unless every head's support buffers in ``state_dict`` are this model's."""
        for prefix, head in self.policy.named_modules():
            if not isinstance(head, CategoricalHead):
                continue
            for name, buffer in head.named_buffers(recurse=False):
                saved = state_dict.get(f"{prefix}.{name}")
                if saved is None or (
                    saved.shape == buffer.shape and th.equal(saved.to(buffer.device), buffer)
                ):
                    continue
                raise RuntimeError(
                    f"{type(self).__name__}: the saved network {prefix!r} was trained on "
                    f"another support ({saved.numel()} {name} from {float(saved[0]):g} to "
                    f"{float(saved[-1]):g}) than loss={self.loss!r} with v_min={self.v_min:g}, "
                    f"v_max={self.v_max:g}, num_bins={self.num_bins} gives ({buffer.numel()} "
                    f"from {float(buffer[0]):g} to {float(buffer[-1]):g}); load it with the "
                    "loss and support it was saved with (leave 'loss', 'v_min', 'v_max' and "
                    "'num_bins' out of custom_objects)"
                )

    def _excluded_save_params(self) -> list[str]:
        # rebuilt from the saved hyper-parameters by _setup_model()
        return [*super()._excluded_save_params(), "_loss_fn", "_out_of_support"]  # type: ignore[misc]
