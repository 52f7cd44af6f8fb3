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
    FlattenExtractor,
    create_mlp,
)
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from ... import functional as F
from ...support import SupportModule
from ..common.support import check_support_args, make_centers
from ..common.torch_layers import default_cnn_extractor

__all__ = [
    "CategoricalContinuousCritic",
    "CategoricalSACCnnPolicy",
    "CategoricalSACMultiInputPolicy",
    "CategoricalSACPolicy",
]


class CategoricalContinuousCritic(SupportModule, ContinuousCritic):
    """SB3's ``ContinuousCritic`` whose ``n_critics`` Q-networks output ``K`` logits each.

    ``forward`` and ``q1_forward`` return expected Q-values ``(B, 1)`` (a tuple of one per
    critic for ``forward``) over HL-Gauss bins with edges ``linspace(v_min, v_max, K + 1)``,
    so SAC's actor loss is unchanged; :meth:`forward_logits` returns the ``(B, K)`` logits.

    ``observation_space``, ``action_space``, ``net_arch``, ``features_extractor``,
    ``features_dim``, ``activation_fn``, ``normalize_images``, ``n_critics`` and
    ``share_features_extractor`` are as in SB3's ``ContinuousCritic``.

    Args:
        v_min: Lower end of the support (value units, default -10).
        v_max: Upper end (default 10).
        num_bins: Number of bins ``K`` (default 51).

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from stable_baselines3.common.torch_layers import FlattenExtractor
        >>> from hlgauss_torch.sb3 import CategoricalContinuousCritic
        >>> obs_space, action_space = spaces.Box(-1.0, 1.0, (3,)), spaces.Box(-2.0, 2.0, (1,))
        >>> critic = CategoricalContinuousCritic(
        ...     obs_space, action_space, net_arch=[64, 64],
        ...     features_extractor=FlattenExtractor(obs_space), features_dim=3,
        ...     v_min=-100.0, v_max=0.0, num_bins=51,
        ... )
        >>> obs, actions = torch.zeros(5, 3), torch.zeros(5, 1)
        >>> [logits.shape for logits in critic.forward_logits(obs, actions)]  # one per critic
        [torch.Size([5, 51]), torch.Size([5, 51])]
        >>> [q.shape for q in critic(obs, actions)]  # expected Q-values, as SB3's
        [torch.Size([5, 1]), torch.Size([5, 1])]
    """

    centers: th.Tensor
    _support_buffers = ("centers",)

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
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
    ) -> None:
        """Follows stable-baselines3 2.9.2's ``ContinuousCritic.__init__``, with ``K`` outputs."""
        check_support_args(v_min, v_max, num_bins, "histogram")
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
        self.q_networks = []
        for idx in range(n_critics):
            q_net = nn.Sequential(
                *create_mlp(features_dim + action_dim, num_bins, net_arch, activation_fn)
            )
            self.add_module(f"qf{idx}", q_net)  # replaces SB3's scalar head of the same name
            self.q_networks.append(q_net)
        self.register_buffer("centers", make_centers(v_min, v_max, num_bins, "histogram"))

    def forward_logits(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """Logits ``(B, K)`` of each critic.

        Follows stable-baselines3 2.9.2's ``ContinuousCritic.forward``.
        """
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        qvalue_input = th.cat([features, actions], dim=1)
        return tuple(q_net(qvalue_input) for q_net in self.q_networks)

    def probs_from_logits(self, logits: th.Tensor) -> th.Tensor:
        """Softmax probabilities ``(B, K)`` of one critic's logits ``(B, K)``, in float32."""
        return th.softmax(logits.float(), dim=-1)

    def value_from_logits(self, logits: th.Tensor) -> th.Tensor:
        """Expected Q-value ``(B, 1)`` of one critic's logits ``(B, K)``, in float32."""
        return F.expected_value(logits, self.centers).unsqueeze(-1)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """Expected Q-values ``(B, 1)`` of each critic."""
        return tuple(self.value_from_logits(logits) for logits in self.forward_logits(obs, actions))

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Expected Q-value ``(B, 1)`` of the first critic (features without gradient).

        Follows stable-baselines3 2.9.2's ``ContinuousCritic.q1_forward``.
        """
        with th.no_grad():
            features = self.extract_features(obs, self.features_extractor)
        return self.value_from_logits(self.q_networks[0](th.cat([features, actions], dim=1)))


class CategoricalSACPolicy(SACPolicy):
    """SB3's ``SACPolicy`` with :class:`CategoricalContinuousCritic` critics.

    Accepts every argument of SB3's ``SACPolicy`` plus ``v_min`` (default -10), ``v_max``
    (default 10) and ``num_bins`` (default 51). The critic optimizer covers the new heads.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch.sb3 import CategoricalSACPolicy
        >>> policy = CategoricalSACPolicy(  # Pendulum-v1's spaces
        ...     spaces.Box(-8.0, 8.0, (3,)), spaces.Box(-2.0, 2.0, (1,)), lambda _: 3e-4,
        ...     v_min=-1700.0, v_max=0.0, num_bins=101,
        ... )
        >>> obs = torch.zeros(4, 3)
        >>> actions = policy.actor(obs)  # squashed to [-1, 1], as in SB3
        >>> actions.shape
        torch.Size([4, 1])
        >>> [logits.shape for logits in policy.critic.forward_logits(obs, actions)]
        [torch.Size([4, 101]), torch.Size([4, 101])]
        >>> policy.critic_target.centers.shape
        torch.Size([101])
    """

    critic: CategoricalContinuousCritic
    critic_target: CategoricalContinuousCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
    ) -> None:
        check_support_args(v_min, v_max, num_bins, "histogram")
        # Read by make_critic(), which SACPolicy.__init__ calls through _build().
        self.v_min = float(v_min)
        self.v_max = float(v_max)
        self.num_bins = int(num_bins)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )

    def make_critic(
        self, features_extractor: BaseFeaturesExtractor | None = None
    ) -> CategoricalContinuousCritic:
        """A :class:`CategoricalContinuousCritic` on the policy's support.

        Follows stable-baselines3 2.9.2's ``SACPolicy.make_critic``.
        """
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return CategoricalContinuousCritic(
            **critic_kwargs, v_min=self.v_min, v_max=self.v_max, num_bins=self.num_bins
        ).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(v_min=self.v_min, v_max=self.v_max, num_bins=self.num_bins)
        return data


class CategoricalSACCnnPolicy(CategoricalSACPolicy):
    """:class:`CategoricalSACPolicy` for images (``"CnnPolicy"``); keyword arguments only.

    ``features_extractor_class=None`` (default) picks
    :func:`~hlgauss_torch.sb3.default_cnn_extractor`.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch.sb3 import CategoricalSACCnnPolicy
        >>> image = spaces.Box(0.0, 1.0, (10, 10, 3))  # small float image, channels-last
        >>> policy = CategoricalSACCnnPolicy(image, spaces.Box(-1.0, 1.0, (2,)), lambda _: 3e-4)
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
        >>> from hlgauss_torch.sb3 import CategoricalSACMultiInputPolicy
        >>> obs_space = spaces.Dict(
        ...     {"position": spaces.Box(-1.0, 1.0, (3,)), "goal": spaces.Box(-1.0, 1.0, (3,))}
        ... )
        >>> policy = CategoricalSACMultiInputPolicy(
        ...     obs_space, spaces.Box(-1.0, 1.0, (2,)), lambda _: 3e-4, num_bins=21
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
