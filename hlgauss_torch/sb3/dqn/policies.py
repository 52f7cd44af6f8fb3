"""DQN policies whose Q-network ends in a categorical head (mirrors ``stable_baselines3.dqn``).

* :class:`CategoricalQNetwork`: SB3's ``QNetwork`` whose last layer is a
  :class:`~hlgauss_torch.CategoricalHead` with ``K`` logits per action.
  :meth:`~CategoricalQNetwork.forward_logits` returns the logits ``(B, A, K)``;
  :meth:`~CategoricalQNetwork.forward` returns the expected Q-values ``(B, A)``, so SB3's
  ``predict``, epsilon-greedy exploration and ``evaluate_policy`` are unchanged.
* :class:`CategoricalDQNPolicy` (``"MlpPolicy"``), :class:`CategoricalCnnPolicy`
  (``"CnnPolicy"``), :class:`CategoricalMultiInputPolicy` (``"MultiInputPolicy"``): SB3's
  ``DQNPolicy`` building a :class:`CategoricalQNetwork` on the centres it is given, or SB3's
  own ``QNetwork`` without them.

References:
    Farebrother et al. 2024, "Stop Regressing: Training Value Functions via Classification for
    Scalable Deep RL", arXiv 2403.03950.
"""

from __future__ import annotations

from typing import Any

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

from ...heads import CategoricalHead
from ...support import Support
from ..common.torch_layers import MinAtarCNN, default_cnn_extractor

__all__ = [
    "CategoricalCnnPolicy",
    "CategoricalDQNPolicy",
    "CategoricalMultiInputPolicy",
    "CategoricalQNetwork",
]


class CategoricalQNetwork(QNetwork):
    """SB3's ``QNetwork`` ending in a :class:`~hlgauss_torch.CategoricalHead`.

    Features extractor, then an MLP with ``net_arch`` hidden layers, then the head: ``K``
    logits per action over ``centers`` (``(B, A, K)``). ``forward`` returns the expected
    Q-values ``head.value_from_logits(logits)`` of shape ``(B, A)`` (float32), so greedy
    action selection is SB3's ``argmax``.

    Args:
        observation_space: Observation space.
        action_space: ``Discrete`` action space with ``A`` actions.
        features_extractor: Features extractor module.
        features_dim: Number of features it outputs.
        net_arch: Hidden layer sizes (default ``[64, 64]``).
        activation_fn: Activation function.
        normalize_images: Whether to divide uint8 images by 255.
        centers: The support of the loss that trains the network, ``loss.support`` (a
            :class:`~hlgauss_torch.Support`), or its ``(K,)`` bin centres (value units).

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from stable_baselines3.common.torch_layers import FlattenExtractor
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalQNetwork
        >>> obs_space = spaces.Box(-1.0, 1.0, (4,))
        >>> q_net = CategoricalQNetwork(
        ...     obs_space, spaces.Discrete(2), FlattenExtractor(obs_space), features_dim=4,
        ...     centers=HLGaussLoss(0.0, 100.0, 51).centers,
        ... )
        >>> obs = torch.zeros(3, 4)
        >>> logits = q_net.forward_logits(obs)  # (B, A, K)
        >>> logits.shape
        torch.Size([3, 2, 51])
        >>> q_net.head.value_from_logits(logits).shape, q_net(obs).shape  # Q-values (B, A)
        (torch.Size([3, 2]), torch.Size([3, 2]))
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        *,
        centers: Support | th.Tensor,
    ) -> None:
        """Follows stable-baselines3 2.9.2's ``QNetwork.__init__``, ending in the head."""
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            features_dim=features_dim,
            net_arch=net_arch,
            activation_fn=activation_fn,
            normalize_images=normalize_images,
        )
        hidden = create_mlp(self.features_dim, 0, self.net_arch, activation_fn)
        last_dim = self.net_arch[-1] if self.net_arch else self.features_dim
        head = CategoricalHead(last_dim, centers, n_outputs=int(self.action_space.n))
        self.q_net = nn.Sequential(*hidden, head)

    @property
    def head(self) -> CategoricalHead:
        """The categorical head: ``head.centers``, ``head.value_from_logits(logits)``."""
        return self.q_net[-1]  # type: ignore[return-value]

    @property
    def centers(self) -> th.Tensor:
        """The head's ``(K,)`` bin centres."""
        return self.head.centers

    def forward_logits(self, obs: PyTorchObs) -> th.Tensor:
        """Logits ``(B, A, K)`` over the support for every action.

        Follows stable-baselines3 2.9.2's ``QNetwork.forward``.
        """
        return self.q_net(self.extract_features(obs, self.features_extractor))

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """Expected Q-values ``(B, A)``."""
        return self.head.value_from_logits(self.forward_logits(obs))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "centers": self.centers}


class CategoricalDQNPolicy(DQNPolicy):
    """SB3's ``DQNPolicy`` (online and target Q-networks) on a categorical support.

    Accepts every argument of SB3's ``DQNPolicy`` plus ``centers``: given, the Q-networks
    are :class:`CategoricalQNetwork` on them; ``None``, they are SB3's own ``QNetwork`` (what
    :class:`~hlgauss_torch.sb3.HLGaussDQN` trains with ``loss="huber"`` or ``"mse"``).
    ``HLGaussDQN`` passes its loss's support; give it the support as ``v_min``, ``v_max``
    and ``num_bins``, as arguments or in ``policy_kwargs`` (rl-zoo3 style).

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
        centers: The support of the loss that trains the networks (``loss.support``, or its
            ``(K,)`` bin centres), or ``None`` for SB3's scalar Q-network.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalDQNPolicy
        >>> policy = CategoricalDQNPolicy(
        ...     spaces.Box(-1.0, 1.0, (4,)), spaces.Discrete(2), lr_schedule=lambda _: 1e-3,
        ...     centers=HLGaussLoss(0.0, 100.0, 21).centers,
        ... )
        >>> policy.q_net.forward_logits(torch.zeros(3, 4)).shape  # online network, (B, A, K)
        torch.Size([3, 2, 21])
        >>> policy.q_net_target(torch.zeros(3, 4)).shape  # target network, Q-values (B, A)
        torch.Size([3, 2])
        >>> action, _ = policy.predict(torch.zeros(4).numpy(), deterministic=True)
        >>> action.shape, int(action) in (0, 1)
        ((), True)
    """

    q_net: CategoricalQNetwork | QNetwork
    q_net_target: CategoricalQNetwork | QNetwork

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
        centers: Support | th.Tensor | None = None,
    ) -> None:
        self.centers = centers  # read by make_q_net(), which DQNPolicy.__init__ calls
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

    def make_q_net(self) -> CategoricalQNetwork | QNetwork:  # type: ignore[override]
        """A fresh Q-network with its own features extractor: SB3's without ``centers``.

        Follows stable-baselines3 2.9.2's ``DQNPolicy.make_q_net``.
        """
        if self.centers is None:
            return super().make_q_net()
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return CategoricalQNetwork(**net_args, centers=self.centers).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "centers": self.centers}


class CategoricalCnnPolicy(CategoricalDQNPolicy):
    """:class:`CategoricalDQNPolicy` for images (``"CnnPolicy"``); extra arguments by keyword.

    ``features_extractor_class=None`` (default) picks
    :func:`~hlgauss_torch.sb3.default_cnn_extractor`: ``NatureCNN`` (with SB3's checks) for
    images of at least 36x36, :class:`~hlgauss_torch.sb3.MinAtarCNN` for smaller ones
    (MinAtar). Other arguments as :class:`CategoricalDQNPolicy`.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalCnnPolicy
        >>> minatar_like = spaces.Box(0, 1, (10, 10, 4), dtype=bool)  # MinAtar Breakout
        >>> policy = CategoricalCnnPolicy(
        ...     minatar_like, spaces.Discrete(3), lambda _: 1e-4,
        ...     centers=HLGaussLoss(-10.0, 10.0, 51).centers,
        ... )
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
        *,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        normalize_images: bool = True,
        **kwargs: Any,
    ) -> None:
        if features_extractor_class is None:
            features_extractor_class = default_cnn_extractor(observation_space, normalize_images)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            features_extractor_class=features_extractor_class,
            normalize_images=normalize_images,
            **kwargs,
        )


class CategoricalMultiInputPolicy(CategoricalDQNPolicy):
    """:class:`CategoricalDQNPolicy` for ``Dict`` observations (``"MultiInputPolicy"``).

    Uses SB3's ``CombinedExtractor`` by default; extra arguments by keyword, as
    :class:`CategoricalDQNPolicy`'s.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch import C51Loss
        >>> from hlgauss_torch.sb3 import CategoricalMultiInputPolicy
        >>> obs_space = spaces.Dict(
        ...     {"position": spaces.Box(-1.0, 1.0, (3,)), "velocity": spaces.Box(-1.0, 1.0, (2,))}
        ... )
        >>> policy = CategoricalMultiInputPolicy(
        ...     obs_space, spaces.Discrete(4), lambda _: 1e-3,
        ...     centers=C51Loss(-10.0, 10.0, 51).centers,
        ... )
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
        *,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            features_extractor_class=features_extractor_class,
            **kwargs,
        )
