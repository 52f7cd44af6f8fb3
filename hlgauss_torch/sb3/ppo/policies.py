"""Actor-critic policies whose value head outputs logits (mirrors ``stable_baselines3.ppo``).

:class:`CategoricalActorCriticPolicy`: SB3's actor-critic policy whose value head is a
:class:`~hlgauss_torch.CategoricalHead` with ``K`` logits; ``forward``, ``predict_values`` and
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
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule

from ...heads import CategoricalHead
from ...support import Support
from ..common.torch_layers import MinAtarCNN, default_cnn_extractor

__all__ = [
    "CategoricalActorCriticCnnPolicy",
    "CategoricalActorCriticPolicy",
    "CategoricalMultiInputActorCriticPolicy",
]


class CategoricalActorCriticPolicy(ActorCriticPolicy):
    """SB3's ``ActorCriticPolicy`` whose value head is a :class:`~hlgauss_torch.CategoricalHead`.

    ``value_net`` outputs ``K`` logits ``(B, K)`` over ``centers`` (the loss's bin centres);
    ``forward``, ``predict_values`` and ``evaluate_actions`` return the expected value
    ``value_net.value_from_logits(logits)`` as ``(B, 1)``, exactly where SB3's do, so
    rollout collection, GAE and time-limit bootstrapping are SB3's own;
    :meth:`evaluate_actions_with_logits` and :meth:`forward_value_logits` expose the logits.
    The optimizer covers every parameter, the new head included.

    Accepts every argument of SB3's ``ActorCriticPolicy`` (by keyword after ``lr_schedule``)
    plus:

    Args:
        centers: The support of the loss that trains the critic, ``loss.support`` (a
            :class:`~hlgauss_torch.Support`), or its ``(K,)`` bin centres;
            :class:`~hlgauss_torch.sb3.HLGaussPPO` passes its loss's support.

    With ``ortho_init=True`` (default) the value head gets an orthogonal initialisation with
    gain 0.01, as SB3 gives the action head: the initial value distribution is close to
    uniform (maximum entropy) rather than random.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalActorCriticPolicy
        >>> policy = CategoricalActorCriticPolicy(
        ...     spaces.Box(-1.0, 1.0, (4,)), spaces.Discrete(2), lambda _: 3e-4,
        ...     centers=HLGaussLoss(0.0, 100.0, 51).centers,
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

    value_net: CategoricalHead  # type: ignore[assignment]  # SB3 annotates nn.Linear

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        *,
        centers: Support | th.Tensor,
        **kwargs: Any,
    ) -> None:
        self.centers = centers  # read by _build(), which ActorCriticPolicy.__init__ calls
        if kwargs.get("net_arch") is None and kwargs.get("features_extractor_class") is MinAtarCNN:
            kwargs["net_arch"] = []
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        """SB3's ``_build``, then the categorical value head and an optimizer covering it.

        Follows stable-baselines3 2.9.2's ``ActorCriticPolicy._build`` (its initialisation of
        the value head and its optimizer).
        """
        super()._build(lr_schedule)
        self.value_net = CategoricalHead(self.mlp_extractor.latent_dim_vf, self.centers).to(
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

    def _values(self, value_logits: th.Tensor) -> th.Tensor:
        """Expected values ``(B, 1)`` of value logits ``(B, K)``, SB3's ``value_net`` shape."""
        return self.value_net.value_from_logits(value_logits).unsqueeze(-1)

    def forward(
        self, obs: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Actions, expected values ``(B, 1)`` and log-probabilities of the actions.

        Follows stable-baselines3 2.9.2's ``ActorCriticPolicy.forward``.
        """
        latent_pi, latent_vf = self._latents(obs)
        values = self._values(self.value_net(latent_vf))
        distribution = self._get_action_dist_from_latent(latent_pi)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        actions = actions.reshape((-1, *self.action_space.shape))  # type: ignore[misc]
        return actions, values, log_prob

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
        return self.value_net(latent_vf), log_prob, entropy

    def evaluate_actions(
        self, obs: PyTorchObs, actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """Expected values ``(B, 1)``, log-likelihoods and entropies, as SB3's."""
        value_logits, log_prob, entropy = self.evaluate_actions_with_logits(obs, actions)
        return self._values(value_logits), log_prob, entropy

    def forward_value_logits(self, obs: PyTorchObs) -> th.Tensor:
        """Value logits ``(B, K)`` for the observations (``predict_values`` gives their value).

        Follows stable-baselines3 2.9.2's ``ActorCriticPolicy.predict_values``.
        """
        features = super(ActorCriticPolicy, self).extract_features(obs, self.vf_features_extractor)
        latent_vf = self.mlp_extractor.forward_critic(features)
        return self.value_net(latent_vf)

    def predict_values(self, obs: PyTorchObs) -> th.Tensor:
        """Expected values ``(B, 1)``, as SB3's."""
        return self._values(self.forward_value_logits(obs))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "centers": self.centers}


class CategoricalActorCriticCnnPolicy(CategoricalActorCriticPolicy):
    """:class:`CategoricalActorCriticPolicy` for images (``"CnnPolicy"``).

    ``features_extractor_class=None`` (default) picks
    :func:`~hlgauss_torch.sb3.default_cnn_extractor` (``NatureCNN``, with SB3's checks, for
    images of at least 36x36, :class:`~hlgauss_torch.sb3.MinAtarCNN` for smaller ones).

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalActorCriticCnnPolicy
        >>> minatar_like = spaces.Box(0, 1, (10, 10, 4), dtype=bool)  # MinAtar Breakout
        >>> policy = CategoricalActorCriticCnnPolicy(
        ...     minatar_like, spaces.Discrete(3), lambda _: 3e-4,
        ...     centers=HLGaussLoss(0.0, 50.0, 51).centers,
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


class CategoricalMultiInputActorCriticPolicy(CategoricalActorCriticPolicy):
    """:class:`CategoricalActorCriticPolicy` for ``Dict`` observations (``"MultiInputPolicy"``).

    Uses SB3's ``CombinedExtractor`` by default. Arguments as
    :class:`CategoricalActorCriticPolicy`.

    Examples:
        >>> import torch
        >>> from gymnasium import spaces
        >>> from hlgauss_torch import HLGaussLoss
        >>> from hlgauss_torch.sb3 import CategoricalMultiInputActorCriticPolicy
        >>> obs_space = spaces.Dict(
        ...     {"position": spaces.Box(-1.0, 1.0, (3,)), "velocity": spaces.Box(-1.0, 1.0, (2,))}
        ... )
        >>> policy = CategoricalMultiInputActorCriticPolicy(
        ...     obs_space, spaces.Discrete(4), lambda _: 3e-4,
        ...     centers=HLGaussLoss(-10.0, 10.0, 21).centers,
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
