"""Actor-critic policies whose value head outputs logits (mirrors ``stable_baselines3.ppo``).

:class:`CategoricalActorCriticPolicy`: SB3's actor-critic policy whose value head
(:class:`CategoricalValueHead`) outputs ``K`` logits; ``forward``, ``predict_values`` and
``evaluate_actions`` return the expected value ``(B, 1)``, so rollouts, GAE and time-limit
bootstrapping are SB3's own.

References:
    Farebrother et al. 2024, "Stop Regressing: Training Value Functions via Classification for
    Scalable Deep RL", arXiv 2403.03950.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from ... import _deprecation
from ... import functional as F
from ...support import SupportModule
from ..common.support import check_support_args, make_centers
from ..common.torch_layers import MinAtarCNN, default_cnn_extractor

__all__ = [
    "CategoricalActorCriticCnnPolicy",
    "CategoricalActorCriticPolicy",
    "CategoricalMultiInputActorCriticPolicy",
    "CategoricalValueHead",
]


class CategoricalValueHead(SupportModule):
    """Value head with ``K`` logits whose ``forward`` returns the expected value ``(B, 1)``.

    Replaces SB3's ``value_net = nn.Linear(latent_dim_vf, 1)``: SB3 code calling
    ``value_net(latent)`` gets the expected value ``sum_k softmax(l)_k c_k``, and
    :meth:`forward_logits` gives the ``(B, K)`` logits the HL-Gauss loss trains.

    Args:
        in_features: Size of the critic's latent vector.
        centers: ``(K,)`` bin centres (value units).

    Examples:
        >>> import torch
        >>> from hlgauss_torch.sb3 import CategoricalValueHead, make_centers
        >>> head = CategoricalValueHead(64, make_centers(0.0, 100.0, 51, "histogram"))
        >>> latent = torch.zeros(8, 64)
        >>> head.forward_logits(latent).shape
        torch.Size([8, 51])
        >>> head(latent).shape  # expected value, SB3's value_net shape
        torch.Size([8, 1])
        >>> _ = torch.nn.init.zeros_(head.linear.weight), torch.nn.init.zeros_(head.linear.bias)
        >>> round(head(latent[:1]).item(), 4)  # uniform logits: the mean of the centres
        50.0
    """

    centers: th.Tensor
    _support_buffers = ("centers",)

    def __init__(self, in_features: int, centers: th.Tensor) -> None:
        super().__init__()
        self.linear = nn.Linear(in_features, int(centers.numel()))
        self.register_buffer("centers", centers.detach().clone().float())

    def forward_logits(self, latent_vf: th.Tensor) -> th.Tensor:
        """Logits ``(B, K)``."""
        return self.linear(latent_vf)

    logits = _deprecation.Alias("forward_logits")

    def probs_from_logits(self, logits: th.Tensor) -> th.Tensor:
        """Softmax probabilities ``(B, K)`` of logits ``(B, K)``, in float32."""
        return th.softmax(logits.float(), dim=-1)

    def value_from_logits(self, logits: th.Tensor) -> th.Tensor:
        """Expected value ``(B, 1)`` of logits ``(B, K)``, in float32."""
        return F.expected_value(logits, self.centers).unsqueeze(-1)

    def forward(self, latent_vf: th.Tensor) -> th.Tensor:
        """Expected value ``(B, 1)``."""
        return self.value_from_logits(self.forward_logits(latent_vf))


class CategoricalActorCriticPolicy(ActorCriticPolicy):
    """SB3's ``ActorCriticPolicy`` with a categorical critic (``K`` value logits).

    The value head is a :class:`CategoricalValueHead` over HL-Gauss bins with edges
    ``linspace(v_min, v_max, K + 1)``. ``forward``, ``predict_values`` and
    ``evaluate_actions`` return the expected value ``(B, 1)`` exactly as SB3's do, so
    rollout collection, GAE and time-limit bootstrapping are SB3's own;
    :meth:`evaluate_actions_with_logits` and :meth:`forward_value_logits` expose the logits.
    The optimizer covers every parameter, the new head included.

    Accepts every argument of SB3's ``ActorCriticPolicy`` plus:

    Args:
        v_min: Lower end of the support (value units, default -10).
        v_max: Upper end of the support (value units, default 10).
        num_bins: Number of bins ``K`` (default 51).

    With ``ortho_init=True`` (default) the value head gets an orthogonal initialisation with
    gain 0.01, as SB3 gives the action head: the initial value distribution is close to
    uniform (maximum entropy) rather than random.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch.sb3 import CategoricalActorCriticPolicy
        >>> policy = CategoricalActorCriticPolicy(
        ...     spaces.Box(-1.0, 1.0, (4,)), spaces.Discrete(2), lambda _: 3e-4,
        ...     v_min=0.0, v_max=100.0, num_bins=51,
        ... )
        >>> obs = torch.zeros(3, 4)
        >>> policy.predict_values(obs).shape  # expected value, as SB3's
        torch.Size([3, 1])
        >>> policy.forward_value_logits(obs).shape
        torch.Size([3, 51])
        >>> logits, log_prob, entropy = policy.evaluate_actions_with_logits(
        ...     obs, torch.tensor([0, 1, 0])
        ... )
        >>> logits.shape, log_prob.shape, entropy.shape
        (torch.Size([3, 51]), torch.Size([3]), torch.Size([3]))
    """

    value_net: CategoricalValueHead  # type: ignore[assignment]  # SB3 annotates nn.Linear

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        ortho_init: bool = True,
        use_sde: bool = False,
        log_std_init: float = 0.0,
        full_std: bool = True,
        use_expln: bool = False,
        squash_output: bool = False,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = True,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
    ) -> None:
        check_support_args(v_min, v_max, num_bins, "histogram")
        # Read by _build(), which ActorCriticPolicy.__init__ calls.
        self.v_min = float(v_min)
        self.v_max = float(v_max)
        self.num_bins = int(num_bins)
        if net_arch is None and features_extractor_class is MinAtarCNN:
            net_arch = []
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            ortho_init=ortho_init,
            use_sde=use_sde,
            log_std_init=log_std_init,
            full_std=full_std,
            use_expln=use_expln,
            squash_output=squash_output,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            share_features_extractor=share_features_extractor,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        """SB3's ``_build``, then the categorical value head and an optimizer covering it.

        Follows stable-baselines3 2.9.2's ``ActorCriticPolicy._build`` (its initialisation of
        the value head and its optimizer).
        """
        super()._build(lr_schedule)
        centers = make_centers(self.v_min, self.v_max, self.num_bins, "histogram")
        self.value_net = CategoricalValueHead(self.mlp_extractor.latent_dim_vf, centers).to(
            self.device
        )
        if self.ortho_init:
            self.value_net.apply(lambda m: self.init_weights(m, gain=0.01))
        # SB3's _build made the optimizer before the head was replaced: remake it so that it
        # covers the new head's parameters (and not the discarded scalar head's).
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def _latents(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """Actor and critic latents.

        Follows stable-baselines3 2.9.2's ``ActorCriticPolicy.forward``.
        """
        features = self.extract_features(obs)
        if self.share_features_extractor:
            return self.mlp_extractor(features)
        pi_features, vf_features = features
        return (
            self.mlp_extractor.forward_actor(pi_features),
            self.mlp_extractor.forward_critic(vf_features),
        )

    def evaluate_actions_with_logits(
        self, obs: PyTorchObs, actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """Like ``evaluate_actions`` but returns the value logits ``(B, K)`` first.

        Follows stable-baselines3 2.9.2's ``ActorCriticPolicy.evaluate_actions``.

        Returns:
            ``(value_logits (B, K), log_prob (B,), entropy (B,) or None)``.
        """
        latent_pi, latent_vf = self._latents(obs)
        distribution = self._get_action_dist_from_latent(latent_pi)
        log_prob = distribution.log_prob(actions)
        entropy = distribution.entropy()
        return self.value_net.forward_logits(latent_vf), log_prob, entropy

    def forward_value_logits(self, obs: PyTorchObs) -> th.Tensor:
        """Value logits ``(B, K)`` for the observations (``predict_values`` gives their value).

        Follows stable-baselines3 2.9.2's ``ActorCriticPolicy.predict_values``.
        """
        features = super(ActorCriticPolicy, self).extract_features(obs, self.vf_features_extractor)
        latent_vf = self.mlp_extractor.forward_critic(features)
        return self.value_net.forward_logits(latent_vf)

    predict_value_logits = _deprecation.Alias("forward_value_logits")

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(v_min=self.v_min, v_max=self.v_max, num_bins=self.num_bins)
        return data


class CategoricalActorCriticCnnPolicy(CategoricalActorCriticPolicy):
    """:class:`CategoricalActorCriticPolicy` for images (``"CnnPolicy"``).

    ``features_extractor_class=None`` (default) picks
    :func:`~hlgauss_torch.sb3.default_cnn_extractor` (``NatureCNN``, with SB3's checks, for
    images of at least 36x36, :class:`~hlgauss_torch.sb3.MinAtarCNN` for smaller ones).

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch.sb3 import CategoricalActorCriticCnnPolicy
        >>> minatar_like = spaces.Box(0, 1, (10, 10, 4), dtype=bool)  # MinAtar Breakout
        >>> policy = CategoricalActorCriticCnnPolicy(
        ...     minatar_like, spaces.Discrete(3), lambda _: 3e-4, v_min=0.0, v_max=50.0
        ... )
        >>> type(policy.features_extractor).__name__
        'MinAtarCNN'
        >>> obs = torch.zeros(2, 10, 10, 4)
        >>> policy.predict_values(obs).shape, policy.forward_value_logits(obs).shape
        (torch.Size([2, 1]), torch.Size([2, 51]))
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        ortho_init: bool = True,
        use_sde: bool = False,
        log_std_init: float = 0.0,
        full_std: bool = True,
        use_expln: bool = False,
        squash_output: bool = False,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = True,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
    ) -> None:
        if features_extractor_class is None:
            features_extractor_class = default_cnn_extractor(observation_space, normalize_images)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch,
            activation_fn,
            ortho_init,
            use_sde,
            log_std_init,
            full_std,
            use_expln,
            squash_output,
            features_extractor_class,
            features_extractor_kwargs,
            share_features_extractor,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
            v_min,
            v_max,
            num_bins,
        )


class CategoricalMultiInputActorCriticPolicy(CategoricalActorCriticPolicy):
    """:class:`CategoricalActorCriticPolicy` for ``Dict`` observations (``"MultiInputPolicy"``).

    Uses SB3's ``CombinedExtractor`` by default. Arguments as
    :class:`CategoricalActorCriticPolicy`.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch.sb3 import CategoricalMultiInputActorCriticPolicy
        >>> obs_space = spaces.Dict(
        ...     {"position": spaces.Box(-1.0, 1.0, (3,)), "velocity": spaces.Box(-1.0, 1.0, (2,))}
        ... )
        >>> policy = CategoricalMultiInputActorCriticPolicy(
        ...     obs_space, spaces.Discrete(4), lambda _: 3e-4, num_bins=21
        ... )
        >>> obs = {"position": torch.zeros(5, 3), "velocity": torch.zeros(5, 2)}
        >>> policy.predict_values(obs).shape, policy.forward_value_logits(obs).shape
        (torch.Size([5, 1]), torch.Size([5, 21]))
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        ortho_init: bool = True,
        use_sde: bool = False,
        log_std_init: float = 0.0,
        full_std: bool = True,
        use_expln: bool = False,
        squash_output: bool = False,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = True,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        v_min: float = -10.0,
        v_max: float = 10.0,
        num_bins: int = 51,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch,
            activation_fn,
            ortho_init,
            use_sde,
            log_std_init,
            full_std,
            use_expln,
            squash_output,
            features_extractor_class,
            features_extractor_kwargs,
            share_features_extractor,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
            v_min,
            v_max,
            num_bins,
        )
