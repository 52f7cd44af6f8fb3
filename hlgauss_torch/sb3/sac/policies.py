"""SAC policies whose critics output logits (mirrors ``stable_baselines3.sac.policies``).

References:
    Farebrother et al. 2024, "Stop Regressing: Training Value Functions via Classification for
    Scalable Deep RL", arXiv 2403.03950. Haarnoja et al. 2018, arXiv 1801.01290.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    create_mlp,
)
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from ...heads import CategoricalHead
from ...support import Support
from ..common.torch_layers import default_cnn_extractor

__all__ = [
    "CategoricalContinuousCritic",
    "CategoricalSACCnnPolicy",
    "CategoricalSACMultiInputPolicy",
    "CategoricalSACPolicy",
]


class CategoricalContinuousCritic(ContinuousCritic):
    """SB3's ``ContinuousCritic`` whose ``n_critics`` Q-networks end in categorical heads.

    Each Q-network is SB3's MLP ending in a :class:`~hlgauss_torch.CategoricalHead` with
    ``K`` logits over ``centers``. ``forward`` and ``q1_forward`` return expected Q-values
    ``(B, 1)`` (a tuple of one per critic for ``forward``), ``head.value_from_logits`` of the
    logits, so SAC's actor loss is unchanged; :meth:`forward_logits` returns the ``(B, K)``
    logits.

    ``observation_space``, ``action_space``, ``net_arch``, ``features_extractor``,
    ``features_dim``, ``activation_fn``, ``normalize_images``, ``n_critics`` and
    ``share_features_extractor`` are as in SB3's ``ContinuousCritic``.

    Args:
        centers: The support of the loss that trains the critics, ``loss.support`` (a
            :class:`~hlgauss_torch.Support`), or its ``(K,)`` bin centres.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from stable_baselines3.common.torch_layers import FlattenExtractor
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalContinuousCritic
        >>> obs_space, action_space = spaces.Box(-1.0, 1.0, (3,)), spaces.Box(-2.0, 2.0, (1,))
        >>> critic = CategoricalContinuousCritic(
        ...     obs_space, action_space, net_arch=[64, 64],
        ...     features_extractor=FlattenExtractor(obs_space), features_dim=3,
        ...     centers=HLGaussLoss(-100.0, 0.0, 51).centers,
        ... )
        >>> obs, actions = torch.zeros(5, 3), torch.zeros(5, 1)
        >>> [logits.shape for logits in critic.forward_logits(obs, actions)]  # one per critic
        [torch.Size([5, 51]), torch.Size([5, 51])]
        >>> [q.shape for q in critic(obs, actions)]  # expected Q-values, as SB3's
        [torch.Size([5, 1]), torch.Size([5, 1])]
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = True,
        *,
        centers: Support | th.Tensor,
    ) -> None:
        """Follows stable-baselines3 2.9.2's ``ContinuousCritic.__init__``, ending in heads."""
        super().__init__(
            observation_space,
            action_space,
            net_arch,
            features_extractor,
            features_dim,
            activation_fn=activation_fn,
            normalize_images=normalize_images,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )
        action_dim = get_action_dim(self.action_space)
        last_dim = net_arch[-1] if net_arch else features_dim + action_dim
        self.q_networks = []
        for idx in range(n_critics):
            hidden = create_mlp(features_dim + action_dim, 0, net_arch, activation_fn)
            q_net = nn.Sequential(*hidden, CategoricalHead(last_dim, centers))
            self.add_module(f"qf{idx}", q_net)  # replaces SB3's scalar head of the same name
            self.q_networks.append(q_net)

    @property
    def heads(self) -> tuple[CategoricalHead, ...]:
        """The critics' categorical heads, one per critic, all on the same support."""
        return tuple(q_net[-1] for q_net in self.q_networks)  # type: ignore[index,misc]

    def forward_logits(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """Logits ``(B, K)`` of each critic.

        Follows stable-baselines3 2.9.2's ``ContinuousCritic.forward``.
        """
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        qvalue_input = th.cat([features, actions], dim=1)
        return tuple(q_net(qvalue_input) for q_net in self.q_networks)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """Expected Q-values ``(B, 1)`` of each critic."""
        return tuple(
            head.value_from_logits(logits).unsqueeze(-1)
            for head, logits in zip(self.heads, self.forward_logits(obs, actions))
        )

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Expected Q-value ``(B, 1)`` of the first critic (features without gradient).

        Follows stable-baselines3 2.9.2's ``ContinuousCritic.q1_forward``.
        """
        with th.no_grad():
            features = self.extract_features(obs, self.features_extractor)
        logits = self.q_networks[0](th.cat([features, actions], dim=1))
        return self.heads[0].value_from_logits(logits).unsqueeze(-1)


class CategoricalSACPolicy(SACPolicy):
    """SB3's ``SACPolicy`` with :class:`CategoricalContinuousCritic` critics.

    Accepts every argument of SB3's ``SACPolicy`` (by keyword after ``lr_schedule``) plus
    ``centers``, the support of the loss that trains the critics (``loss.support``, or its
    ``(K,)`` bin centres; :class:`~hlgauss_torch.sb3.HLGaussSAC` passes its loss's support).
    The critic optimizer covers the new heads.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalSACPolicy
        >>> policy = CategoricalSACPolicy(  # Pendulum-v1's spaces
        ...     spaces.Box(-8.0, 8.0, (3,)), spaces.Box(-2.0, 2.0, (1,)), lambda _: 3e-4,
        ...     centers=HLGaussLoss(-1700.0, 0.0, 101).centers,
        ... )
        >>> obs = torch.zeros(4, 3)
        >>> actions = policy.actor(obs)  # squashed to [-1, 1], as in SB3
        >>> actions.shape
        torch.Size([4, 1])
        >>> [logits.shape for logits in policy.critic.forward_logits(obs, actions)]
        [torch.Size([4, 101]), torch.Size([4, 101])]
        >>> policy.critic_target.heads[0].centers.shape
        torch.Size([101])
    """

    critic: CategoricalContinuousCritic
    critic_target: CategoricalContinuousCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        *,
        centers: Support | th.Tensor,
        **kwargs: Any,
    ) -> None:
        self.centers = centers  # read by make_critic(), which SACPolicy.__init__ calls
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def make_critic(
        self, features_extractor: BaseFeaturesExtractor | None = None
    ) -> CategoricalContinuousCritic:
        """A :class:`CategoricalContinuousCritic` on the policy's centres.

        Follows stable-baselines3 2.9.2's ``SACPolicy.make_critic``.
        """
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return CategoricalContinuousCritic(**critic_kwargs, centers=self.centers).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "centers": self.centers}


class CategoricalSACCnnPolicy(CategoricalSACPolicy):
    """:class:`CategoricalSACPolicy` for images (``"CnnPolicy"``); keyword arguments only.

    ``features_extractor_class=None`` (default) picks
    :func:`~hlgauss_torch.sb3.default_cnn_extractor`.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalSACCnnPolicy
        >>> image = spaces.Box(0.0, 1.0, (10, 10, 3))  # small float image, channels-last
        >>> policy = CategoricalSACCnnPolicy(
        ...     image, spaces.Box(-1.0, 1.0, (2,)), lambda _: 3e-4,
        ...     centers=HLGaussLoss(-10.0, 10.0, 51).centers,
        ... )
        >>> type(policy.critic.features_extractor).__name__
        'MinAtarCNN'
        >>> obs = torch.zeros(4, 10, 10, 3)
        >>> policy.critic.forward_logits(obs, policy.actor(obs))[0].shape
        torch.Size([4, 51])
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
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


class CategoricalSACMultiInputPolicy(CategoricalSACPolicy):
    """:class:`CategoricalSACPolicy` for ``Dict`` observations; keyword arguments only.

    Uses SB3's ``CombinedExtractor`` by default.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalSACMultiInputPolicy
        >>> obs_space = spaces.Dict(
        ...     {"position": spaces.Box(-1.0, 1.0, (3,)), "goal": spaces.Box(-1.0, 1.0, (3,))}
        ... )
        >>> policy = CategoricalSACMultiInputPolicy(
        ...     obs_space, spaces.Box(-1.0, 1.0, (2,)), lambda _: 3e-4,
        ...     centers=HLGaussLoss(-10.0, 10.0, 21).centers,
        ... )
        >>> obs = {"position": torch.zeros(4, 3), "goal": torch.zeros(4, 3)}
        >>> [q.shape for q in policy.critic(obs, policy.actor(obs))]
        [torch.Size([4, 1]), torch.Size([4, 1])]
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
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
