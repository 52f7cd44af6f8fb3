"""DQN policies: a Q-network with a categorical head, and the scalar one of the baselines.

* :class:`CategoricalQNetwork`: a Q-network whose last layer outputs ``K`` logits per action.
  :meth:`~CategoricalQNetwork.forward_logits` returns the logits ``(B, A, K)``;
  :meth:`~CategoricalQNetwork.forward` returns the expected Q-values ``(B, A)``, so SB3's
  ``predict``, epsilon-greedy exploration and ``evaluate_policy`` are unchanged.
* :class:`ScalarQNetwork`: SB3's ``QNetwork`` (one output per action), for the MSE and Huber
  baselines.
* :class:`CategoricalDQNPolicy` (``"MlpPolicy"``), :class:`CategoricalCnnPolicy`
  (``"CnnPolicy"``), :class:`CategoricalMultiInputPolicy` (``"MultiInputPolicy"``): SB3's
  ``DQNPolicy`` building the network its ``loss`` trains (:func:`q_network_class`).

References:
    Farebrother et al. 2024, "Stop Regressing: Training Value Functions via Classification for
    Scalable Deep RL", arXiv 2403.03950.
"""

from __future__ import annotations

from typing import Any, Literal

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    create_mlp,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.dqn.policies import DQNPolicy, QNetwork
from torch import nn

from ... import _deprecation
from ... import functional as F
from ..._validation import check_choice
from ...support import SupportModule
from ..common.support import Layout, check_support_args, make_centers
from ..common.torch_layers import MinAtarCNN, default_cnn_extractor

__all__ = [
    "LOSSES",
    "SCALAR_LOSSES",
    "CategoricalCnnPolicy",
    "CategoricalDQNPolicy",
    "CategoricalMultiInputPolicy",
    "CategoricalQNetwork",
    "DQNLoss",
    "ScalarQNetwork",
    "q_network_class",
]

DQNLoss = Literal["hl_gauss", "two_hot", "c51", "mse", "huber", "mse_categorical"]
LOSSES: tuple[str, ...] = ("hl_gauss", "two_hot", "c51", "mse", "huber", "mse_categorical")
#: The losses trained on :class:`ScalarQNetwork`; every other one on :class:`CategoricalQNetwork`.
SCALAR_LOSSES: tuple[str, ...] = ("mse", "huber")
_LAYOUT_FOR_LOSS: dict[str, Layout] = {
    "hl_gauss": "histogram",
    "mse_categorical": "histogram",
    "two_hot": "atoms",
    "c51": "atoms",
}
#: the loss a policy saved with the former ``head_type`` argument builds the same network for
_LOSS_FOR_HEAD_TYPE: dict[str, str] = {"histogram": "hl_gauss", "atoms": "two_hot", "scalar": "mse"}


def q_network_class(loss: str) -> type[CategoricalQNetwork] | type[ScalarQNetwork]:
    """The Q-network class ``loss`` trains.

    :class:`ScalarQNetwork` for ``"mse"`` and ``"huber"``, :class:`CategoricalQNetwork` for the
    others.

    Examples:
        >>> q_network_class("hl_gauss").__name__, q_network_class("huber").__name__
        ('CategoricalQNetwork', 'ScalarQNetwork')
    """
    check_choice("loss", loss, LOSSES)
    return ScalarQNetwork if loss in SCALAR_LOSSES else CategoricalQNetwork


def loss_for_head_type(loss: str, head_type: str) -> str:
    """``loss`` if it trains the network the deprecated ``head_type`` named, else one that does.

    Raises:
        ValueError: For a ``head_type`` other than ``"histogram"``, ``"atoms"``, ``"scalar"``.
    """
    check_choice("head_type", head_type, tuple(_LOSS_FOR_HEAD_TYPE))
    if head_type == "scalar":
        return loss if loss in SCALAR_LOSSES else _LOSS_FOR_HEAD_TYPE[head_type]
    return loss if _LAYOUT_FOR_LOSS.get(loss) == head_type else _LOSS_FOR_HEAD_TYPE[head_type]


def _legacy_loss(loss: str, head_type: str | None) -> str:
    """``loss``, or for a policy given the deprecated ``head_type``, a loss of that network."""
    if head_type is None:
        return loss
    _deprecation.warn(
        "the policy argument head_type", "loss (HLGaussDQN passes its own)", stacklevel=4
    )
    return loss_for_head_type(loss, head_type)


class ScalarQNetwork(QNetwork):
    """SB3's ``QNetwork``, one Q-value per action: the network of the MSE and Huber baselines.

    The same network as SB3's (arguments as ``QNetwork``'s), so that ``HLGaussDQN(loss="huber")``
    is SB3's DQN. Loads the parameters of scalar models saved when the categorical class also
    served the scalar losses (their empty ``centers`` buffer is dropped).

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from stable_baselines3.common.torch_layers import FlattenExtractor
        >>> obs_space = spaces.Box(-1.0, 1.0, (4,))
        >>> q_net = ScalarQNetwork(
        ...     obs_space, spaces.Discrete(2), FlattenExtractor(obs_space), features_dim=4
        ... )
        >>> q_net(torch.zeros(3, 4)).shape
        torch.Size([3, 2])
    """

    def _load_from_state_dict(
        self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any
    ) -> None:
        legacy = state_dict.get(prefix + "centers")
        if legacy is not None and legacy.numel() == 0:
            del state_dict[prefix + "centers"]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class CategoricalQNetwork(SupportModule, QNetwork):
    """Q-network whose last layer outputs ``K`` logits per action.

    A subclass of SB3's ``QNetwork``: features extractor, then an MLP with ``net_arch`` hidden
    layers, then a linear layer with ``A * K`` outputs reshaped to logits ``(B, A, K)``.
    ``forward`` returns the expected Q-values ``sum_k softmax(logits)_k c_k`` of shape
    ``(B, A)`` (float32), so greedy action selection is SB3's ``argmax``.

    Args:
        observation_space: Observation space.
        action_space: ``Discrete`` action space with ``A`` actions.
        features_extractor: Features extractor module.
        features_dim: Number of features it outputs.
        net_arch: Hidden layer sizes (default ``[64, 64]``).
        activation_fn: Activation function.
        normalize_images: Whether to divide uint8 images by 255.
        v_min: Lower end of the support (value units, default -10).
        v_max: Upper end of the support (value units, default 10).
        num_bins: Number of bins ``K`` (default 51).
        layout: ``"histogram"`` (default; HL-Gauss bins) or ``"atoms"`` (Two-Hot, C51); see
            :func:`~hlgauss_torch.sb3.make_centers`.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from stable_baselines3.common.torch_layers import FlattenExtractor
        >>> from hlgauss_torch.sb3 import CategoricalQNetwork
        >>> obs_space = spaces.Box(-1.0, 1.0, (4,))
        >>> q_net = CategoricalQNetwork(
        ...     obs_space, spaces.Discrete(2), FlattenExtractor(obs_space), features_dim=4,
        ...     v_min=0.0, v_max=100.0, num_bins=51,
        ... )
        >>> obs = torch.zeros(3, 4)
        >>> logits = q_net.forward_logits(obs)  # (B, A, K)
        >>> logits.shape
        torch.Size([3, 2, 51])
        >>> q_net.value_from_logits(logits).shape, q_net(obs).shape  # expected Q-values (B, A)
        (torch.Size([3, 2]), torch.Size([3, 2]))
    """

    centers: th.Tensor
    _support_buffers = ("centers",)

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
        layout: Layout = "histogram",
    ) -> None:
        """Follows stable-baselines3 2.9.2's ``QNetwork.__init__``, with ``A * K`` outputs."""
        check_support_args(v_min, v_max, num_bins, layout)
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            features_dim=features_dim,
            net_arch=net_arch,
            activation_fn=activation_fn,
            normalize_images=normalize_images,
        )
        self.v_min = float(v_min)
        self.v_max = float(v_max)
        self.num_bins = int(num_bins)
        self.layout: Layout = layout
        self.n_actions = int(self.action_space.n)
        layers = create_mlp(
            self.features_dim, self.n_actions * self.num_bins, self.net_arch, activation_fn
        )
        self.q_net = nn.Sequential(*layers)
        self.register_buffer("centers", make_centers(v_min, v_max, num_bins, layout))

    def forward_logits(self, obs: PyTorchObs) -> th.Tensor:
        """Logits ``(B, A, K)`` over the support for every action.

        Follows stable-baselines3 2.9.2's ``QNetwork.forward``, reshaping its output.
        """
        out = self.q_net(self.extract_features(obs, self.features_extractor))
        return out.unflatten(-1, (self.n_actions, self.num_bins))

    def probs_from_logits(self, logits: th.Tensor) -> th.Tensor:
        """Softmax probabilities ``(*batch, A, K)`` of logits ``(*batch, A, K)``, in float32."""
        return th.softmax(logits.float(), dim=-1)

    def value_from_logits(self, logits: th.Tensor) -> th.Tensor:
        """Expected Q-values ``(*batch, A)`` of logits ``(*batch, A, K)``, in float32."""
        return F.expected_value(logits, self.centers)

    q_values_from_logits = _deprecation.Alias("value_from_logits")

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """Expected Q-values ``(B, A)``."""
        return self.value_from_logits(self.forward_logits(obs))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(v_min=self.v_min, v_max=self.v_max, num_bins=self.num_bins, layout=self.layout)
        return data


class CategoricalDQNPolicy(DQNPolicy):
    """DQN policy (online and target Q-networks) building the network its ``loss`` trains.

    Accepts every argument of SB3's ``DQNPolicy`` plus the support and the loss:
    :class:`CategoricalQNetwork` (bins for ``"hl_gauss"`` and ``"mse_categorical"``, atoms for
    ``"two_hot"`` and ``"c51"``) or :class:`ScalarQNetwork` (``"mse"``, ``"huber"``). Used by
    :class:`~hlgauss_torch.sb3.HLGaussDQN` as ``"MlpPolicy"``, which passes its ``loss``; the
    support arguments can be given to ``HLGaussDQN`` directly or through ``policy_kwargs``
    (rl-zoo3 style).

    Args:
        observation_space: Observation space.
        action_space: ``Discrete`` action space.
        lr_schedule: Learning-rate schedule.
        net_arch: Hidden layer sizes (default ``[64, 64]``; ``[]`` with ``NatureCNN`` or
            :class:`~hlgauss_torch.sb3.MinAtarCNN`).
        activation_fn: Activation function (default ``nn.ReLU``).
        features_extractor_class: Features extractor (default ``FlattenExtractor``).
        features_extractor_kwargs: Its keyword arguments.
        normalize_images: Whether to divide uint8 images by 255.
        optimizer_class: Optimizer (default Adam).
        optimizer_kwargs: Its keyword arguments, without the learning rate.
        v_min: Lower end of the support (value units, default -10, the paper's Atari setup).
        v_max: Upper end of the support (value units, default 10).
        num_bins: Number of bins ``K`` (default 51).
        loss: The loss that trains the network (one of
            :data:`~hlgauss_torch.sb3.LOSSES`, default ``"hl_gauss"``); ``HLGaussDQN`` sets it.
        head_type: Deprecated; ``loss`` chooses the network.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch.sb3 import CategoricalDQNPolicy
        >>> policy = CategoricalDQNPolicy(
        ...     spaces.Box(-1.0, 1.0, (4,)), spaces.Discrete(2), lr_schedule=lambda _: 1e-3,
        ...     v_min=0.0, v_max=100.0, num_bins=21,
        ... )
        >>> policy.q_net.forward_logits(torch.zeros(3, 4)).shape  # online network, (B, A, K)
        torch.Size([3, 2, 21])
        >>> policy.q_net_target(torch.zeros(3, 4)).shape  # target network, Q-values (B, A)
        torch.Size([3, 2])
        >>> action, _ = policy.predict(torch.zeros(4).numpy(), deterministic=True)
        >>> action.shape, int(action) in (0, 1)
        ((), True)
    """

    q_net: CategoricalQNetwork | ScalarQNetwork  # type: ignore[assignment]
    q_net_target: CategoricalQNetwork | ScalarQNetwork  # type: ignore[assignment]

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
        loss: DQNLoss = "hl_gauss",
        head_type: str | None = None,
    ) -> None:
        loss = _legacy_loss(loss, head_type)  # type: ignore[assignment]
        check_choice("loss", loss, LOSSES)
        check_support_args(v_min, v_max, num_bins, _LAYOUT_FOR_LOSS.get(loss, "histogram"))
        # Read by make_q_net(), which DQNPolicy.__init__ calls through _build().
        self.v_min = float(v_min)
        self.v_max = float(v_max)
        self.num_bins = int(num_bins)
        self.loss: DQNLoss = loss
        if net_arch is None and features_extractor_class is MinAtarCNN:
            net_arch = []
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )

    def make_q_net(self) -> CategoricalQNetwork | ScalarQNetwork:  # type: ignore[override]
        """A fresh Q-network of :func:`q_network_class` with its own features extractor.

        Follows stable-baselines3 2.9.2's ``DQNPolicy.make_q_net``.
        """
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        if self.loss in SCALAR_LOSSES:
            return ScalarQNetwork(**net_args).to(self.device)
        return CategoricalQNetwork(
            **net_args,
            v_min=self.v_min,
            v_max=self.v_max,
            num_bins=self.num_bins,
            layout=_LAYOUT_FOR_LOSS[self.loss],
        ).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(v_min=self.v_min, v_max=self.v_max, num_bins=self.num_bins, loss=self.loss)
        return data


class CategoricalCnnPolicy(CategoricalDQNPolicy):
    """:class:`CategoricalDQNPolicy` for images (``"CnnPolicy"``).

    ``features_extractor_class=None`` (default) picks
    :func:`~hlgauss_torch.sb3.default_cnn_extractor`: ``NatureCNN`` (with SB3's checks) for
    images of at least 36x36, :class:`~hlgauss_torch.sb3.MinAtarCNN` for smaller ones
    (MinAtar). Other arguments as :class:`CategoricalDQNPolicy`.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch.sb3 import CategoricalCnnPolicy
        >>> minatar_like = spaces.Box(0, 1, (10, 10, 4), dtype=bool)  # MinAtar Breakout
        >>> policy = CategoricalCnnPolicy(minatar_like, spaces.Discrete(3), lambda _: 1e-4)
        >>> type(policy.q_net.features_extractor).__name__
        'MinAtarCNN'
        >>> policy.q_net.forward_logits(torch.zeros(2, 10, 10, 4)).shape
        torch.Size([2, 3, 51])
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
        loss: DQNLoss = "hl_gauss",
        head_type: str | None = None,
    ) -> None:
        if features_extractor_class is None:
            features_extractor_class = default_cnn_extractor(observation_space, normalize_images)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch,
            activation_fn,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
            v_min,
            v_max,
            num_bins,
            loss,
            head_type,
        )


class CategoricalMultiInputPolicy(CategoricalDQNPolicy):
    """:class:`CategoricalDQNPolicy` for ``Dict`` observations (``"MultiInputPolicy"``).

    Uses SB3's ``CombinedExtractor`` by default. Arguments as :class:`CategoricalDQNPolicy`.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch.sb3 import CategoricalMultiInputPolicy
        >>> obs_space = spaces.Dict(
        ...     {"position": spaces.Box(-1.0, 1.0, (3,)), "velocity": spaces.Box(-1.0, 1.0, (2,))}
        ... )
        >>> policy = CategoricalMultiInputPolicy(obs_space, spaces.Discrete(4), lambda _: 1e-3)
        >>> obs = {"position": torch.zeros(5, 3), "velocity": torch.zeros(5, 2)}
        >>> policy.q_net.forward_logits(obs).shape
        torch.Size([5, 4, 51])
        >>> policy.q_net(obs).shape
        torch.Size([5, 4])
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
        loss: DQNLoss = "hl_gauss",
        head_type: str | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch,
            activation_fn,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
            v_min,
            v_max,
            num_bins,
            loss,
            head_type,
        )
