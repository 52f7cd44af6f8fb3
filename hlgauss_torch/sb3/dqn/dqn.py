"""``HLGaussDQN``: SB3's DQN with a categorical Q-network trained by classification."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar, cast

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.dqn import DQN
from torch import nn
from torch.nn import functional as F

from ... import functional as hf
from ...heads import CategoricalHead
from ...losses import C51Loss
from ..common.minatar import maybe_register_minatar
from ..common.out_of_support import target_range_stats
from ..common.support import (
    CATEGORICAL_LOSSES,
    DEFAULT_SIGMA_RATIO,
    LOSSES,
    CategoricalAlgorithm,
    DQNLoss,
    resolve_support,
    support_is_automatic,
)
from .policies import (
    CategoricalCnnPolicy,
    CategoricalDQNPolicy,
    CategoricalMultiInputPolicy,
    CategoricalQNetwork,
)

__all__ = ["LOSSES", "DQNLoss", "HLGaussDQN"]

#: Gradient steps whose logits ``train()`` keeps before reducing their entropy (bounds memory).
_ENTROPY_CHUNK = 64

SelfHLGaussDQN = TypeVar("SelfHLGaussDQN", bound="HLGaussDQN")


class HLGaussDQN(CategoricalAlgorithm, DQN):
    """DQN whose Q-network is trained with a cross-entropy loss (Farebrother et al. 2024).

    A subclass of SB3's ``DQN`` (``isinstance(model, DQN)`` holds) that accepts every ``DQN``
    argument in the same place and overrides only the policy and :meth:`train`. The
    Q-network (:class:`~hlgauss_torch.sb3.CategoricalQNetwork`) ends in a
    :class:`~hlgauss_torch.CategoricalHead` with ``K`` logits per action; its ``forward``
    returns the expected Q-values, so ``predict``, epsilon-greedy exploration,
    ``evaluate_policy``, target-network updates, n-step replay, vectorised environments and
    callbacks are SB3's own.

    For each sampled transition the TD target ``y = r + gamma_n (1 - done) Q_target(s', a*)``
    uses SB3's replay data as SB3 defines it: ``dones`` excludes time-limit truncations and
    ``discounts`` carries ``gamma ** n`` for n-step returns. ``a*`` is the target network's
    greedy action, or the online network's with ``double_q=True``. The target distribution
    is built for that one action only. Losses:

    * ``"hl_gauss"`` (default): cross-entropy against a Gaussian of width ``sigma`` around
      ``y`` integrated over ``K`` bins with edges ``linspace(v_min, v_max, K + 1)`` (paper
      §3.1; Imani & White 2018).
    * ``"two_hot"``: cross-entropy against the Two-Hot distribution of ``y`` on ``K`` atoms
      ``linspace(v_min, v_max, K)`` (paper §3.1; MuZero).
    * ``"c51"``: cross-entropy against C51's projection of ``r + gamma_n (1 - done) Z'``
      (paper §3.2, eq. 3.4; Bellemare et al. 2017), with ``Z'`` the target network's
      distribution for ``a*``.
    * ``"huber"``: the switch's off position, SB3's ``DQN`` itself: SB3's ``QNetwork`` trained
      by SB3's ``DQN.train``.
    * ``"mse"``: the paper's regression baseline, SB3's ``DQN`` with the squared error in
      place of the Huber loss.

    The scalar losses ignore the support arguments, warn about nothing and log what SB3's
    ``DQN`` logs; they take no ``double_q``.

    The algorithm builds its loss from ``loss``, ``v_min``, ``v_max``, ``num_bins``,
    ``sigma`` and ``sigma_ratio`` (validated there) and gives the loss's centres to the
    policy. ``load`` refuses, with a ``RuntimeError`` naming the fix, a model whose networks
    were saved on another support (e.g. a ``"c51"`` model loaded with
    ``custom_objects={"loss": "hl_gauss"}``).

    Returns outside ``[v_min, v_max]``: targets are clipped into the support (HL-Gauss puts the
    Gaussian's outside mass on the end bin, Two-Hot and C51 put it on the end atom), so the
    network cannot represent Q-values outside it; the fraction of such targets is logged as
    ``train/target_out_of_support``, and a :meth:`train` call where it exceeds 1 % warns
    (:class:`~hlgauss_torch.sb3.OutOfSupportWarning`, on the model's 1st, 10th, 100th, ... such
    call) with the targets' range and a suggested support; ``model.out_of_support`` holds the
    record (:class:`~hlgauss_torch.sb3.common.OutOfSupportMonitor`). Choose the range from the
    reward bounds with :func:`hlgauss_torch.support.return_range` (e.g. ``(0, 100)`` for
    CartPole at ``gamma=0.99``). HL-Gauss reads values within about ``sigma`` of the ends out
    with a bias towards the inside; :func:`hlgauss_torch.support.padded_range` widens the
    range to remove it (see ``benchmarks/README.md`` for its measured effect).

    Logged under ``train/`` by the categorical losses (one device sync per :meth:`train`
    call, none per gradient step): ``loss``, ``n_updates``, ``target_out_of_support``
    (fraction of TD targets outside ``[v_min, v_max]``), ``target_min`` and ``target_max``
    (the finite targets' range) and ``q_entropy`` (mean entropy in nats of the predicted
    distribution for the taken action).

    The optimizer is SB3's (Adam) unless ``policy_kwargs`` chooses another, and gradients are
    clipped by PyTorch's ``clip_grad_norm_``, as in SB3.

    Every other argument (``learning_rate``, ``buffer_size``, ``learning_starts``,
    ``batch_size``, ``tau``, ``gamma``, ``train_freq``, ``gradient_steps``,
    ``replay_buffer_class``, ``replay_buffer_kwargs``, ``optimize_memory_usage``, ``n_steps``,
    ``target_update_interval``, ``exploration_fraction``, ``exploration_initial_eps``,
    ``exploration_final_eps``, ``max_grad_norm``, ``stats_window_size``, ``tensorboard_log``,
    ``policy_kwargs``, ``verbose``, ``seed``, ``device``, ``_init_setup_model``) is SB3's
    ``DQN`` argument, in the same position with the same default.

    Args:
        policy: ``"MlpPolicy"``, ``"CnnPolicy"`` (``NatureCNN``, with SB3's checks, for images
            of at least 36x36, :class:`~hlgauss_torch.sb3.MinAtarCNN` for smaller ones such as
            MinAtar), ``"MultiInputPolicy"`` or a :class:`~hlgauss_torch.sb3.CategoricalDQNPolicy`
            class.
        env: Environment or its id; ids ``"MinAtar/..."`` are registered on the fly.
        loss: One of ``"hl_gauss"`` (default), ``"two_hot"``, ``"c51"``, ``"mse"``, ``"huber"``.
        v_min: Lower end of the support in return units. May be given here or in
            ``policy_kwargs``, not differently in both. Without ``v_min`` and ``v_max`` the
            model picks and grows its support itself (automatic support, see
            :class:`~hlgauss_torch.sb3.common.CategoricalAlgorithm`); with only one, the
            other is the paper's Atari default (-10 or 10).
        v_max: Upper end of the support. Same rules.
        num_bins: Number of bins / atoms ``K >= 2`` (default 51); an automatic support
            starts with these. Same rules.
        sigma: HL-Gauss standard deviation in return units; default ``sigma_ratio`` times the
            bin width ``(v_max - v_min) / num_bins``.
        sigma_ratio: ``sigma / bin_width`` (default 0.75, the paper's Table 4: mass on about
            6 bins). Only used by ``"hl_gauss"``.
        double_q: Select ``a*`` with the online network and evaluate it with the target network
            (van Hasselt et al. 2016). Default ``False`` (SB3's DQN); categorical losses only.
        max_bins: The most bins an automatic support grows to (default ``5 * num_bins``).

    Raises:
        ValueError: For an unknown ``loss`` (naming the valid choices), ``v_min >= v_max``,
            ``num_bins < 2``, a non-positive ``sigma``/``sigma_ratio``, a support given
            differently in ``policy_kwargs`` and as an argument, ``double_q`` with a scalar
            loss, or a ``max_bins`` below ``num_bins``.
        TypeError: For a policy class that is not a ``CategoricalDQNPolicy``.

    References:
        Farebrother et al. 2024, "Stop Regressing: Training Value Functions via Classification
        for Scalable Deep RL", arXiv 2403.03950. Bellemare et al. 2017, arXiv 1707.06887.

    Examples:
        >>> from hlgauss_torch.sb3 import HLGaussDQN
        >>> model = HLGaussDQN("MlpPolicy", "CartPole-v1", v_min=0.0, v_max=100.0, seed=0)
        >>> model.q_net.forward_logits(model.q_net.obs_to_tensor(model.env.reset())[0]).shape
        torch.Size([1, 2, 51])
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": CategoricalDQNPolicy,
        "CnnPolicy": CategoricalCnnPolicy,
        "MultiInputPolicy": CategoricalMultiInputPolicy,
    }
    q_net: CategoricalQNetwork
    q_net_target: CategoricalQNetwork
    policy: CategoricalDQNPolicy
    _targets_name = "TD targets"

    def __init__(
        self,
        policy: str | type[CategoricalDQNPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = 10000,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        max_grad_norm: float = 10,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        *,
        loss: DQNLoss = "hl_gauss",
        v_min: float | None = None,
        v_max: float | None = None,
        num_bins: int | None = None,
        sigma: float | None = None,
        sigma_ratio: float = DEFAULT_SIGMA_RATIO,
        double_q: bool = False,
        max_bins: int | None = None,
    ) -> None:
        auto = support_is_automatic(policy_kwargs, v_min, v_max)
        kwargs, v_min_, v_max_, num_bins_ = resolve_support(policy_kwargs, v_min, v_max, num_bins)
        if double_q and loss in LOSSES and loss not in CATEGORICAL_LOSSES:
            raise ValueError(
                f"double_q=True needs a categorical loss, got loss={loss!r}, which trains as "
                "SB3's DQN does: leave double_q out, or choose one of "
                f"{', '.join(map(repr, CATEGORICAL_LOSSES))}"
            )
        maybe_register_minatar(env)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            target_update_interval=target_update_interval,
            exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.loss: DQNLoss = loss
        self.v_min = v_min_
        self.v_max = v_max_
        self.num_bins = num_bins_
        self.sigma = sigma
        self.sigma_ratio = sigma_ratio
        self.double_q = bool(double_q)
        self._init_support(auto, max_bins)
        if _init_setup_model:
            self._setup_model()

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """Runs ``gradient_steps`` updates on minibatches of ``batch_size`` replay samples.

        ``"huber"`` runs SB3's own ``DQN.train`` and ``"mse"`` :meth:`_train_mse`. For the
        categorical losses: Follows stable-baselines3 2.9.2's ``DQN.train``, the same
        sampling, n-step discounts, gradient clipping and logging, with :meth:`_loss` in
        place of its TD loss and the statistics synced once per call.
        """
        if self._loss_fn is None:
            if self.loss == "huber":
                return super().train(gradient_steps, batch_size)
            return self._train_mse(gradient_steps, batch_size)
        self._pick_support(self._replay_rewards())
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        # The diagnostics' inputs are kept (detached) and reduced in batches of steps, in a few
        # ops rather than a few small ops per step, with one host sync after the loop.
        losses: list[th.Tensor] = []
        targets: list[th.Tensor] = []
        rewards: list[th.Tensor] = []
        step_discounts: list[th.Tensor] = []
        predictions: list[th.Tensor] = []
        entropy_sums: list[th.Tensor] = []
        for _ in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # For n-step replay, discounts are gamma ** n (fewer steps at episode ends).
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            loss, target_q, current_logits = self._loss(
                replay_data.observations,
                replay_data.actions,
                replay_data.next_observations,
                replay_data.rewards,
                replay_data.dones,
                discounts,
            )
            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            losses.append(loss.detach())
            targets.append(target_q)
            rewards.append(replay_data.rewards)
            if isinstance(discounts, th.Tensor):
                step_discounts.append(discounts)
            predictions.append(current_logits)
            if len(predictions) == _ENTROPY_CHUNK:  # bounds the logits kept
                entropy_sums.append(hf.categorical_entropy(th.cat(predictions)).sum())
                predictions = []
        if predictions:
            entropy_sums.append(hf.categorical_entropy(th.cat(predictions)).sum())

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if not losses:
            return None
        all_discounts = th.cat(step_discounts) if step_discounts else self.gamma
        mean_loss, q_entropy, *target_stats = self._diagnostics(
            losses, targets, entropy_sums, th.cat(rewards), all_discounts
        )
        self.logger.record("train/loss", mean_loss)
        self.logger.record("train/target_out_of_support", target_stats[0])
        self.logger.record("train/target_min", target_stats[1])
        self.logger.record("train/target_max", target_stats[2])
        self.logger.record("train/q_entropy", q_entropy)
        last_observations = replay_data.observations
        with th.no_grad():
            target_stats = self._grow_to(
                target_stats, lambda: self.q_net.forward_logits(last_observations)
            )
        self._out_of_support.update(target_stats, self.num_timesteps, self.logger)
        self._record_support()
        return None

    def _replay_rewards(self) -> np.ndarray:
        """The rewards stored in the replay buffer so far, ``(n, n_envs)``."""
        buffer = self.replay_buffer
        assert buffer is not None
        return buffer.rewards[: buffer.buffer_size if buffer.full else buffer.pos]

    def _support_parts(
        self,
    ) -> tuple[CategoricalHead, list[nn.Module], list[th.optim.Optimizer]]:
        return self.q_net.head, [self.q_net_target.head], [self.policy.optimizer]

    def _train_mse(self, gradient_steps: int, batch_size: int = 100) -> None:
        """SB3's ``DQN.train`` with the squared error in place of the Huber loss.

        Follows stable-baselines3 2.9.2's ``DQN.train``; only the loss line differs.
        """
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        # Update learning rate according to schedule
        self._update_learning_rate(self.policy.optimizer)

        losses = []
        for _ in range(gradient_steps):
            # Sample replay buffer
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

            with th.no_grad():
                # Compute the next Q-values using the target network
                next_q_values = self.q_net_target(replay_data.next_observations)
                # Follow greedy policy: use the one with the highest value
                next_q_values, _ = next_q_values.max(dim=1)
                # Avoid potential broadcast issue
                next_q_values = next_q_values.reshape(-1, 1)
                # 1-step TD target
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values  # noqa: E501  # fmt: skip

            # Get current Q-values estimates
            current_q_values = self.q_net(replay_data.observations)

            # Retrieve the q-values for the actions from the replay buffer
            current_q_values = th.gather(current_q_values, dim=1, index=replay_data.actions.long())

            # Compute the squared error (the paper's regression baseline)
            loss = F.mse_loss(current_q_values, target_q_values)
            losses.append(loss.item())

            # Optimize the policy
            self.policy.optimizer.zero_grad()
            loss.backward()
            # Clip gradient norm
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

        # Increase update counter
        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))

    def _diagnostics(
        self,
        losses: list[th.Tensor],
        targets: list[th.Tensor],
        entropy_sums: list[th.Tensor],
        rewards: th.Tensor,
        discounts: th.Tensor | float,
    ) -> list[float]:
        """Mean loss and entropy over a :meth:`train` call, then its target statistics.

        The entropy (nats) is that of the predicted distributions. The target statistics are
        :func:`~hlgauss_torch.sb3.common.target_range_stats`'s: the fraction of TD targets
        outside ``[v_min, v_max]``, their finite range and the rewards' return bounds.

        Args:
            losses: One 0-d loss per gradient step.
            targets: One ``(B, 1)`` TD target per step.
            entropy_sums: Sums over the taken actions' predicted distributions of their
                entropy, one per batch of steps.
            rewards: The steps' ``(B, 1)`` rewards, concatenated.
            discounts: Their discounts, concatenated, or ``gamma``.
        """
        target_q = th.cat(targets)
        entropy = th.stack(entropy_sums).sum() / target_q.shape[0]
        stats = target_range_stats(target_q, rewards, discounts, self.v_min, self.v_max)
        means = th.stack((th.stack(losses).float().mean(), entropy.float()))
        return th.cat((means, stats)).tolist()  # the one sync

    def _loss(
        self,
        observations: Any,
        actions: th.Tensor,
        next_observations: Any,
        rewards: th.Tensor,
        dones: th.Tensor,
        discounts: th.Tensor | float,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Loss of one minibatch and the inputs of its diagnostics (categorical losses).

        Args:
            observations: Batch of ``B`` observations (tensor or dict of tensors).
            actions: ``(B, 1)`` actions taken.
            next_observations: Batch of next observations.
            rewards: ``(B, 1)`` (n-step) rewards.
            dones: ``(B, 1)`` terminal flags, time-limit truncations excluded.
            discounts: ``(B, 1)`` per-sample discounts or the float ``gamma``.

        Returns:
            ``(loss, TD targets (B, 1), detached logits (B, K) of the taken actions)``. No
            host sync.
        """
        loss_fn = cast(nn.Module, self._loss_fn)
        with th.no_grad():
            if self.loss == "c51":  # the greedy action's distribution is the target's
                target_head = self.q_net_target.head
                next_logits = self.q_net_target.forward_logits(next_observations)  # (B, A, K)
                next_probs = target_head.probs_from_logits(next_logits)
                next_q = target_head.value_from_logits(next_logits)  # (B, A)
            else:
                next_q = self.q_net_target(next_observations)
            if self.double_q:
                next_actions = self.q_net(next_observations).argmax(dim=1, keepdim=True)
                next_value = next_q.gather(1, next_actions)  # (B, 1)
            else:
                next_value, next_actions = next_q.max(dim=1, keepdim=True)
            target_q = rewards + (1.0 - dones) * discounts * next_value  # (B, 1)
            if self.loss == "c51":
                k = next_probs.shape[-1]
                greedy = next_probs.gather(1, next_actions.unsqueeze(-1).expand(-1, 1, k))
                target_probs = cast(C51Loss, loss_fn).project(
                    greedy.squeeze(1), rewards, discounts, dones
                )

        logits = self.q_net.forward_logits(observations)  # (B, A, K)
        b, a, k = logits.shape
        # the taken actions' rows of the (B * A, K) logits: a row copy whose backward adds
        # rows, where gather over (B, A, K) indexes element by element
        rows = th.arange(0, b * a, a, device=logits.device) + actions.long().view(-1)
        current_logits = logits.reshape(b * a, k).index_select(0, rows)  # (B, K)
        target = target_probs if self.loss == "c51" else target_q
        return loss_fn(current_logits, target), target_q, current_logits.detach()

    def learn(
        self: SelfHLGaussDQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "HLGaussDQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfHLGaussDQN:
        """Trains for ``total_timesteps`` environment steps.

        Follows stable-baselines3 2.9.2's ``DQN.learn`` (its signature and defaults).
        """
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
