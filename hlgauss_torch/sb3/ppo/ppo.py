"""``HLGaussPPO``: SB3's PPO with a categorical critic trained by HL-Gauss cross-entropy."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import explained_variance
from stable_baselines3.ppo import PPO
from torch import nn

from ... import functional as F
from ...heads import CategoricalHead
from ...losses import HLGaussLoss
from ..common.minatar import maybe_register_minatar
from ..common.support import (
    DEFAULT_SIGMA_RATIO,
    CategoricalAlgorithm,
    make_loss,
    resolve_support,
    support_is_automatic,
)
from .policies import (
    CategoricalActorCriticCnnPolicy,
    CategoricalActorCriticPolicy,
    CategoricalMultiInputActorCriticPolicy,
)

__all__ = ["HLGaussPPO"]

SelfHLGaussPPO = TypeVar("SelfHLGaussPPO", bound="HLGaussPPO")


class HLGaussPPO(CategoricalAlgorithm, PPO):
    """PPO whose critic is trained by classification: HL-Gauss cross-entropy vs the returns.

    A subclass of SB3's ``PPO`` that accepts every ``PPO`` argument in the same place. The
    policy (:class:`~hlgauss_torch.sb3.CategoricalActorCriticPolicy`) has a value head with
    ``K`` logits over bins with edges ``linspace(v_min, v_max, K + 1)``; its expected value is
    what rollouts, GAE and time-limit bootstrapping use, unchanged. The value loss is the
    HL-Gauss cross-entropy of the value logits against the TD(lambda) returns, as the paper does
    for an IMPALA critic (§4.2.2), in place of PPO's MSE; ``vf_coef`` weights it as before (its
    scale is now nats, about ``log K`` at the start, not squared return units). Returns outside
    ``[v_min, v_max]`` are clipped to the support; their fraction is logged as
    ``train/target_out_of_support``, and a :meth:`train` call where it exceeds 1 % warns
    (:class:`~hlgauss_torch.sb3.OutOfSupportWarning`, on the model's 1st, 10th, 100th, ... such
    call) with the returns' range and a suggested support; ``model.out_of_support`` holds the
    record (:class:`~hlgauss_torch.sb3.common.OutOfSupportMonitor`). Pick the range with
    :func:`hlgauss_torch.support.return_range` (or normalise rewards with ``VecNormalize``).

    ``clip_range_vf`` has the meaning it has in SB3: SB3 computes the MSE on
    ``old_value + clamp(value - old_value, -c, c)``, which gives a sample no value gradient
    once its prediction has moved more than ``c`` from the rollout's value. Here, samples
    whose *expected* value has moved more than ``c`` (return units) from the rollout's value
    are masked out of the cross-entropy (they count as 0 in the mean over the minibatch), so
    they get no value gradient either; ``train/value_clip_fraction`` logs their share.

    Logged under ``train/`` as SB3's PPO (``entropy_loss``, ``policy_gradient_loss``,
    ``value_loss`` (cross-entropy, nats), ``approx_kl``, ``clip_fraction``, ``loss``,
    ``explained_variance``, ``n_updates``, ``clip_range``, ``clip_range_vf``), plus
    ``target_out_of_support``, ``target_min``, ``target_max`` (the returns' range) and
    ``value_entropy`` (entropy of the predicted value
    distribution, nats). Statistics stay on the device until the end of :meth:`train`
    (one sync per call; one per minibatch only with ``target_kl``, which needs it).

    The optimizer is SB3's (Adam with ``eps=1e-5``) unless ``policy_kwargs`` chooses another,
    and gradients are clipped by PyTorch's ``clip_grad_norm_``, as in SB3.

    Every other argument (``learning_rate``, ``n_steps``, ``batch_size``, ``n_epochs``,
    ``gamma``, ``gae_lambda``, ``clip_range``, ``clip_range_vf``, ``normalize_advantage``,
    ``ent_coef``, ``vf_coef``, ``max_grad_norm``, ``use_sde``, ``sde_sample_freq``,
    ``rollout_buffer_class``, ``rollout_buffer_kwargs``, ``target_kl``, ``stats_window_size``,
    ``tensorboard_log``, ``policy_kwargs``, ``verbose``, ``seed``, ``device``,
    ``_init_setup_model``) is SB3's ``PPO`` argument, in the same position with the same default.

    Args:
        policy: ``"MlpPolicy"``, ``"CnnPolicy"`` (``NatureCNN``, with SB3's checks, for images
            of at least 36x36, :class:`~hlgauss_torch.sb3.MinAtarCNN` for smaller ones),
            ``"MultiInputPolicy"`` or a policy class.
        env: Environment or its id; ids ``"MinAtar/..."`` are registered on the fly.
        v_min: Lower end of the value support in return units. May be given here or in
            ``policy_kwargs``, not differently in both. Without ``v_min`` and ``v_max`` the
            model picks and grows its support itself (automatic support, see
            :class:`~hlgauss_torch.sb3.common.CategoricalAlgorithm`); with only one, the
            other is -10 or 10.
        v_max: Upper end. Same rules.
        num_bins: Number of bins ``K >= 2`` (default 51); an automatic support starts with
            these. Same rules.
        sigma: HL-Gauss standard deviation in return units; default ``sigma_ratio`` times the
            bin width.
        sigma_ratio: ``sigma / bin_width`` (default 0.75, the paper's Table 4).
        max_bins: The most bins an automatic support grows to (default ``5 * num_bins``).

    Raises:
        ValueError: At construction for ``v_min >= v_max``, ``num_bins < 2``, a non-positive
            ``sigma``/``sigma_ratio``, conflicting support arguments or a ``max_bins`` below
            ``num_bins``.

    References:
        Farebrother et al. 2024, "Stop Regressing: Training Value Functions via Classification
        for Scalable Deep RL", arXiv 2403.03950. Schulman et al. 2017, arXiv 1707.06347.

    Examples:
        >>> from hlgauss_torch.sb3 import HLGaussPPO
        >>> model = HLGaussPPO("MlpPolicy", "CartPole-v1", v_min=0.0, v_max=100.0, n_steps=64)
        >>> model.policy.value_net.centers.shape  # a CategoricalHead on the loss's centres
        torch.Size([51])
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": CategoricalActorCriticPolicy,
        "CnnPolicy": CategoricalActorCriticCnnPolicy,
        "MultiInputPolicy": CategoricalMultiInputActorCriticPolicy,
    }
    policy: CategoricalActorCriticPolicy
    loss = "hl_gauss"
    _targets_name = "returns"

    def __init__(
        self,
        policy: str | type[CategoricalActorCriticPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        n_steps: int = 2048,
        batch_size: int = 64,
        n_epochs: int = 10,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        clip_range_vf: float | Schedule | None = None,
        normalize_advantage: bool = True,
        ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        rollout_buffer_class: type[RolloutBuffer] | None = None,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        target_kl: float | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        *,
        v_min: float | None = None,
        v_max: float | None = None,
        num_bins: int | None = None,
        sigma: float | None = None,
        sigma_ratio: float = DEFAULT_SIGMA_RATIO,
        max_bins: int | None = None,
    ) -> None:
        auto = support_is_automatic(policy_kwargs, v_min, v_max)
        kwargs, v_min_, v_max_, num_bins_ = resolve_support(policy_kwargs, v_min, v_max, num_bins)
        if isinstance(clip_range_vf, (int, float)) and not clip_range_vf > 0:
            raise ValueError(
                f"clip_range_vf must be > 0 (return units) or None to disable it, "
                f"got {clip_range_vf}"
            )
        maybe_register_minatar(env)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            n_steps=n_steps,
            batch_size=batch_size,
            n_epochs=n_epochs,
            gamma=gamma,
            gae_lambda=gae_lambda,
            clip_range=clip_range,
            clip_range_vf=clip_range_vf,
            normalize_advantage=normalize_advantage,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            rollout_buffer_class=rollout_buffer_class,
            rollout_buffer_kwargs=rollout_buffer_kwargs,
            target_kl=target_kl,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.v_min = v_min_
        self.v_max = v_max_
        self.num_bins = num_bins_
        self.sigma = sigma
        self.sigma_ratio = sigma_ratio
        self._init_support(auto, max_bins)
        if _init_setup_model:
            self._setup_model()

    def _make_loss(self) -> HLGaussLoss:
        """The HL-Gauss value loss, per sample (``clip_range_vf`` masks samples out of it)."""
        loss = make_loss(
            "hl_gauss",
            self.v_min,
            self.v_max,
            self.num_bins,
            self.sigma,
            self.sigma_ratio,
            reduction="none",
        )
        return cast(HLGaussLoss, loss)

    def train(self) -> None:
        """Updates policy and critic on the rollout buffer (``n_epochs`` passes).

        Follows stable-baselines3 2.9.2's ``PPO.train``, with the HL-Gauss cross-entropy as
        the value loss (``clip_range_vf`` masks samples out of it) and the statistics summed on
        the device and synced once per call.
        """
        self._support_for_returns()
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        clip_range_vf: float | None = None
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]

        # Summed on the device: [pg_loss, value_loss, entropy_loss, clip_fraction,
        # target_out_of_support, value_entropy, value_clip_fraction]; synced once at the end.
        stats = th.zeros(7, device=self.device)
        n_batches = 0
        kl_sum = th.zeros((), device=self.device)
        kl_count = 0
        loss = th.zeros((), device=self.device)
        continue_training = True
        for epoch in range(self.n_epochs):
            kl_sum = th.zeros((), device=self.device)
            kl_count = 0
            for rollout_data in self.rollout_buffer.get(self.batch_size):
                actions = rollout_data.actions
                if isinstance(self.action_space, spaces.Discrete):
                    actions = rollout_data.actions.long().flatten()

                value_logits, log_prob, entropy = self.policy.evaluate_actions_with_logits(
                    rollout_data.observations, actions
                )
                advantages = rollout_data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

                ratio = th.exp(log_prob - rollout_data.old_log_prob)
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -th.min(policy_loss_1, policy_loss_2).mean()

                returns = rollout_data.returns
                value_ce = self._loss_fn(value_logits, returns)  # type: ignore[misc]  # (B,)
                if clip_range_vf is None:
                    value_loss = value_ce.mean()
                    vf_clipped = th.zeros((), device=value_ce.device)
                else:
                    # SB3's clipped value loss gives no gradient to samples whose value moved
                    # more than clip_range_vf from the rollout's: mask those out.
                    values = self.policy.value_net.value_from_logits(value_logits)  # (B,)
                    outside = (values - rollout_data.old_values).abs() > clip_range_vf
                    value_loss = th.where(outside, 0.0, value_ce).mean()
                    vf_clipped = outside.float().mean()

                if entropy is None:
                    entropy_loss = -th.mean(-log_prob)
                else:
                    entropy_loss = -th.mean(entropy)

                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss

                with th.no_grad():
                    log_ratio = log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio)
                    kl_sum = kl_sum + approx_kl_div
                    kl_count += 1
                    stats += th.stack(
                        (
                            policy_loss.detach(),
                            value_loss.detach(),
                            entropy_loss.detach(),
                            th.mean((th.abs(ratio - 1) > clip_range).float()),
                            F.out_of_support_fraction(returns, self.v_min, self.v_max),
                            F.categorical_entropy(value_logits).mean(),
                            vf_clipped,
                        )
                    )
                    n_batches += 1

                # Early stopping needs the KL on the host: only then sync per minibatch.
                if self.target_kl is not None and approx_kl_div.item() > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(
                            f"Early stopping at step {epoch} due to reaching max kl: "
                            f"{approx_kl_div.item():.2f}"
                        )
                    break

                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()

            self._n_updates += 1
            if not continue_training:
                break

        explained_var = explained_variance(
            self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten()
        )
        means = (stats / max(n_batches, 1)).tolist()
        approx_kl = float(kl_sum / max(kl_count, 1))
        pg, vl, ent, clip_frac, oos, v_entropy, vf_clip_frac = means

        self.logger.record("train/entropy_loss", ent)
        self.logger.record("train/policy_gradient_loss", pg)
        self.logger.record("train/value_loss", vl)
        self.logger.record("train/approx_kl", approx_kl)
        self.logger.record("train/clip_fraction", clip_frac)
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_var)
        target_stats = [oos, *self._return_stats()]
        self.logger.record("train/target_out_of_support", oos)
        self.logger.record("train/target_min", target_stats[1])
        self.logger.record("train/target_max", target_stats[2])
        self.logger.record("train/value_entropy", v_entropy)
        if self.auto_support and self.v_min <= target_stats[1] and target_stats[2] <= self.v_max:
            target_stats[0] = 0.0  # grown before training: nothing was clipped
        self._out_of_support.update(target_stats, self.num_timesteps, self.logger)
        self._record_support()
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)
            self.logger.record("train/value_clip_fraction", vf_clip_frac)

    def _support_for_returns(self) -> None:
        """Picks an automatic support from the first rollout, then grows it to the returns.

        The returns are known before the value head trains on them, so they never clip while
        the support is below its cap.
        """
        if not self.auto_support:
            return
        buffer = self.rollout_buffer
        self._pick_support(buffer.rewards)
        returns = buffer.returns[np.isfinite(buffer.returns)]
        if not returns.size:
            return
        outside = float(((returns < self.v_min) | (returns > self.v_max)).mean())
        stats = [outside, float(returns.min()), float(returns.max())]
        with th.no_grad():
            self._grow_to(stats, self._value_logits_sample)

    def _value_logits_sample(self) -> th.Tensor | None:
        """Value logits of up to 256 of the rollout's observations (``None`` for dicts)."""
        observations = self.rollout_buffer.observations
        if isinstance(observations, dict):
            return None
        flat = observations.reshape(-1, *observations.shape[2:])[:256]
        return self.policy.forward_value_logits(th.as_tensor(flat, device=self.device))

    def _support_parts(
        self,
    ) -> tuple[CategoricalHead, list[nn.Module], list[th.optim.Optimizer]]:
        return self.policy.value_net, [], [self.policy.optimizer]

    def _return_stats(self) -> list[float]:
        """Range of the rollout's returns and of its rewards' return bounds (host arrays).

        A reward's return bound is ``r / (1 - gamma)``, with 0 included (see
        :func:`~hlgauss_torch.sb3.common.target_range_stats`). Rewards of steps that ended an
        episode are left out of the bounds: at a time-limit truncation SB3 adds the
        bootstrapped ``gamma * V(s_T)`` to them.
        """
        buffer = self.rollout_buffer
        returns = buffer.returns[np.isfinite(buffer.returns)]
        last_ended = np.asarray(self._last_episode_starts, dtype=buffer.episode_starts.dtype)
        ended = np.concatenate((buffer.episode_starts[1:], last_ended[None]))
        rewards = buffer.rewards[(ended == 0) & np.isfinite(buffer.rewards)]
        scale = 1.0 / (1.0 - self.gamma) if self.gamma < 1 else 1.0
        inf = float("inf")  # (inf, -inf): nothing finite to record
        t_range = (float(returns.min()), float(returns.max())) if returns.size else (inf, -inf)
        if rewards.size:
            b_range = (
                min(0.0, float(rewards.min()) * scale),
                max(0.0, float(rewards.max()) * scale),
            )
        else:
            b_range = (0.0, 0.0) if np.isfinite(buffer.rewards).all() else (inf, -inf)
        return [*t_range, *b_range]

    def learn(
        self: SelfHLGaussPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "HLGaussPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfHLGaussPPO:
        """Trains for ``total_timesteps`` environment steps.

        Follows stable-baselines3 2.9.2's ``PPO.learn`` (its signature and defaults).
        """
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
