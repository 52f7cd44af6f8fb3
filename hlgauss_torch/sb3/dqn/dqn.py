"""``HLGaussDQN``: SB3's DQN with a categorical Q-network trained by classification."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar, cast

import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.dqn import DQN
from torch import nn
from torch.nn import functional as torch_f

from ... import _deprecation
from ... import functional as F
from ..._validation import check_choice
from ...losses import C51Loss, HLGaussLoss, TwoHotLoss
from ..common.minatar import maybe_register_minatar
from ..common.optim import clip_grad_norm, with_fused_adam
from ..common.out_of_support import (
    OutOfSupportMonitor,
    ReportsOutOfSupport,
    target_range_stats,
)
from ..common.support import (
    DEFAULT_SIGMA_RATIO,
    check_algorithm_args,
    check_centers,
    check_policy,
)
from .policies import (
    LOSSES,
    SCALAR_LOSSES,
    CategoricalCnnPolicy,
    CategoricalDQNPolicy,
    CategoricalMultiInputPolicy,
    CategoricalQNetwork,
    DQNLoss,
    ScalarQNetwork,
    loss_for_head_type,
    q_network_class,
)

__all__ = ["LOSSES", "DQNLoss", "HLGaussDQN"]

#: Gradient steps whose logits ``train()`` keeps before reducing their entropy (bounds memory).
_ENTROPY_CHUNK = 64

SelfHLGaussDQN = TypeVar("SelfHLGaussDQN", bound="HLGaussDQN")

_SCALAR_LOSS_FNS = {"mse": torch_f.mse_loss, "huber": torch_f.smooth_l1_loss}


def _check_head_type(policy_kwargs: dict[str, Any], loss: str) -> None:
    """Drops the deprecated ``policy_kwargs["head_type"]``, refusing one that does not fit."""
    head_type = policy_kwargs.pop("head_type", None)
    if head_type is None:
        return
    if loss_for_head_type(loss, head_type) != loss:
        raise ValueError(
            f"policy_kwargs['head_type']={head_type!r} does not fit loss={loss!r}; leave "
            "head_type out: the policy builds the network the loss trains"
        )
    _deprecation.warn(
        "policy_kwargs['head_type']", "loss alone (the policy builds its network)", stacklevel=4
    )


class HLGaussDQN(ReportsOutOfSupport, DQN):
    """DQN whose Q-network is trained with a cross-entropy loss (Farebrother et al. 2024).

    A subclass of SB3's ``DQN`` (``isinstance(model, DQN)`` holds) that accepts every ``DQN``
    argument in the same place and overrides only the policy and :meth:`train`. The
    Q-network (:class:`~hlgauss_torch.sb3.CategoricalQNetwork`) outputs ``K``
    logits per action; its ``forward`` returns the expected Q-values, so ``predict``,
    epsilon-greedy exploration, ``evaluate_policy``, target-network updates, n-step replay,
    vectorised environments and callbacks are SB3's own.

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
    * ``"mse_categorical"``: MSE between the categorical head's expected value and ``y`` (the
      paper's §5.1.1 ablation: the same network, trained by regression).
    * ``"mse"`` and ``"huber"``: SB3's scalar Q-network
      (:class:`~hlgauss_torch.sb3.ScalarQNetwork`) and DQN maths; the support arguments
      are unused except for the ``train/target_out_of_support`` diagnostic. With the same
      seed and optimizer, ``loss="huber"`` trains to exactly the parameters SB3's ``DQN``
      does (gradient clipping included: :func:`~hlgauss_torch.sb3.clip_grad_norm` is
      PyTorch's ``clip_grad_norm_`` bit for bit).

    All six run through the same :meth:`train`, so comparisons are like for like.

    Returns outside ``[v_min, v_max]``: targets are clipped into the support (HL-Gauss puts the
    Gaussian's outside mass on the end bin, Two-Hot and C51 put it on the end atom), so the
    network cannot represent Q-values outside it; the fraction of such targets is logged as
    ``train/target_out_of_support``, and a :meth:`train` call where it exceeds 1 % warns
    (:class:`~hlgauss_torch.sb3.OutOfSupportWarning`, on the model's 1st, 10th, 100th, ... such
    call) with the targets' range and a suggested support; ``model.out_of_support`` holds the
    record (:class:`~hlgauss_torch.sb3.common.ReportsOutOfSupport`). Choose the range from the
    reward bounds with :func:`hlgauss_torch.support.return_range` (e.g. ``(0, 100)`` for
    CartPole at ``gamma=0.99``). HL-Gauss reads values within about ``sigma`` of the ends out
    with a bias towards the inside; widening the range with
    :func:`hlgauss_torch.support.padded_range` removes it and is optional (its effect on a
    single-file CartPole DQN and on MinAtar was within the noise; the rl-zoo3 CartPole recipe
    won without it).

    Logged under ``train/`` (one device sync per :meth:`train` call, none per gradient step):
    ``loss``, ``n_updates``, ``target_out_of_support`` (fraction of TD targets outside
    ``[v_min, v_max]``), ``target_min`` and ``target_max`` (their range) and, for the
    categorical losses, ``q_entropy`` (mean entropy in nats of the predicted distribution for
    the taken action).

    Optimizer: SB3's default, Adam, in PyTorch's fused implementation
    (``policy_kwargs["optimizer_kwargs"]["fused"] = True``, added by
    :func:`~hlgauss_torch.sb3.with_fused_adam` where the PyTorch build supports it and
    the user chose no implementation), as for ``HLGaussPPO`` and ``HLGaussSAC``. It is the
    same update as SB3's for-loop Adam up to float rounding and faster for small networks on
    CPU, which matters more here because the categorical head has ``K`` times the last
    layer's parameters (see the SB3 guide for measurements). Pass
    ``policy_kwargs=dict(optimizer_kwargs=dict(fused=False))`` for SB3's exact default.

    Every other argument (``learning_rate``, ``buffer_size``, ``learning_starts``,
    ``batch_size``, ``tau``, ``gamma``, ``train_freq``, ``gradient_steps``,
    ``replay_buffer_class``, ``replay_buffer_kwargs``, ``optimize_memory_usage``, ``n_steps``,
    ``target_update_interval``, ``exploration_fraction``, ``exploration_initial_eps``,
    ``exploration_final_eps``, ``max_grad_norm``, ``stats_window_size``, ``tensorboard_log``,
    ``policy_kwargs``, ``verbose``, ``seed``, ``device``, ``_init_setup_model``) is SB3's
    ``DQN`` argument, in the same position with the same default.

    Args:
        policy: ``"MlpPolicy"``, ``"CnnPolicy"`` (``NatureCNN``, with SB3's checks, for images
            of at least 36x36, :class:`~hlgauss_torch.sb3.MinAtarCNN` for smaller
            ones such as MinAtar), ``"MultiInputPolicy"`` or a policy class.
        env: Environment or its id; ids ``"MinAtar/..."`` are registered on the fly.
        loss: One of ``"hl_gauss"`` (default), ``"two_hot"``, ``"c51"``, ``"mse"``,
            ``"huber"``, ``"mse_categorical"``.
        v_min: Lower end of the support in return units (default -10, the paper's Atari
            setup). May be given here or in ``policy_kwargs``, not differently in both.
        v_max: Upper end of the support (default 10). Same rules.
        num_bins: Number of bins / atoms ``K >= 2`` (default 51). Same rules.
        sigma: HL-Gauss standard deviation in return units; default ``sigma_ratio`` times the
            bin width ``(v_max - v_min) / num_bins``.
        sigma_ratio: ``sigma / bin_width`` (default 0.75, the paper's Table 4: mass on about
            6 bins). Only used by ``"hl_gauss"``.
        double_q: Select ``a*`` with the online network and evaluate it with the target network
            (van Hasselt et al. 2016). Default ``False`` (SB3's DQN).

    Raises:
        ValueError: At construction, for an unknown ``loss`` (naming the valid choices),
            ``v_min >= v_max``, ``num_bins < 2``, a non-positive ``sigma``/``sigma_ratio`` or a
            support given differently in ``policy_kwargs`` and as an argument.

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
    q_net: CategoricalQNetwork | ScalarQNetwork
    q_net_target: CategoricalQNetwork | ScalarQNetwork
    policy: CategoricalDQNPolicy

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
    ) -> None:
        check_choice("loss", loss, LOSSES)
        kwargs, v_min_, v_max_, num_bins_ = check_algorithm_args(
            type(self), policy, policy_kwargs, v_min, v_max, num_bins, sigma, sigma_ratio
        )
        if kwargs.get("loss", loss) != loss:
            raise ValueError(
                f"loss is given twice with different values: loss={loss!r} and "
                f"policy_kwargs['loss']={kwargs['loss']!r}; pass it once"
            )
        _check_head_type(kwargs, loss)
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
        self.sigma = None if sigma is None else float(sigma)
        self.sigma_ratio = float(sigma_ratio)
        self.double_q = bool(double_q)
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        # The policy builds the network the loss trains. ``head_type`` is what models saved
        # before the loss was passed to the policy carry instead; the loss decides.
        kwargs = {k: v for k, v in self.policy_kwargs.items() if k != "head_type"}
        self.policy_kwargs = with_fused_adam({**kwargs, "loss": self.loss}, self.device)
        super()._setup_model()
        check_policy(type(self).__name__, self.policy, CategoricalDQNPolicy)
        check_policy(type(self).__name__, self.q_net, q_network_class(self.loss))
        # Inside training the TD targets come from the network, so the losses' NaN check
        # (validate_args=True) would only add a device sync (``bool(isnan(target).any())``)
        # to every gradient step; validate_args=False skips it. A NaN target then gives a
        # NaN loss, which SB3's logging shows in ``train/loss``.
        self._loss_fn: nn.Module | None
        if self.loss == "hl_gauss":
            self._loss_fn = HLGaussLoss(
                self.v_min,
                self.v_max,
                self.num_bins,
                sigma=self.sigma,
                sigma_ratio=self.sigma_ratio,
                validate_args=False,
            )
        elif self.loss == "two_hot":
            self._loss_fn = TwoHotLoss(self.v_min, self.v_max, self.num_bins, validate_args=False)
        elif self.loss == "c51":
            self._loss_fn = C51Loss(self.v_min, self.v_max, self.num_bins)
        else:
            self._loss_fn = None
        self._out_of_support = OutOfSupportMonitor(
            type(self).__name__, "TD targets", self.v_min, self.v_max
        )
        if self._loss_fn is not None:
            self._loss_fn = self._loss_fn.to(self.device)
            q_net = cast(CategoricalQNetwork, self.q_net)
            check_centers(type(self).__name__, q_net.centers, self._loss_fn.centers)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """Runs ``gradient_steps`` updates on minibatches of ``batch_size`` replay samples.

        Follows stable-baselines3 2.9.2's ``DQN.train``: the same sampling, n-step discounts,
        gradient clipping and logging, with :meth:`_loss` in place of its TD loss and the
        statistics synced once per call.
        """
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
        params = list(self.policy.parameters())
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
            clip_grad_norm(params, self.max_grad_norm)  # torch's clip_grad_norm_, bit for bit
            self.policy.optimizer.step()
            losses.append(loss.detach())
            targets.append(target_q)
            rewards.append(replay_data.rewards)
            if isinstance(discounts, th.Tensor):
                step_discounts.append(discounts)
            if current_logits is not None:
                predictions.append(current_logits)
                if len(predictions) == _ENTROPY_CHUNK:  # bounds the logits kept
                    entropy_sums.append(F.categorical_entropy(th.cat(predictions)).sum())
                    predictions = []
        if predictions:
            entropy_sums.append(F.categorical_entropy(th.cat(predictions)).sum())

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if not losses:
            return
        all_discounts = th.cat(step_discounts) if step_discounts else self.gamma
        mean_loss, q_entropy, *target_stats = self._diagnostics(
            losses, targets, entropy_sums, th.cat(rewards), all_discounts
        )
        self.logger.record("train/loss", mean_loss)
        self.logger.record("train/target_out_of_support", target_stats[0])
        self.logger.record("train/target_min", target_stats[1])
        self.logger.record("train/target_max", target_stats[2])
        if self._clips_targets():
            self.logger.record("train/q_entropy", q_entropy)
            # the scalar losses do not clip their targets: nothing to warn about
            self._out_of_support.update(target_stats, self.num_timesteps, self.logger)

    def _diagnostics(
        self,
        losses: list[th.Tensor],
        targets: list[th.Tensor],
        entropy_sums: list[th.Tensor],
        rewards: th.Tensor,
        discounts: th.Tensor | float,
    ) -> list[float]:
        """Mean loss and entropy over a :meth:`train` call, then its target statistics.

        The entropy (nats) is that of the predicted distributions (0 for scalar heads). The
        target statistics are :func:`~hlgauss_torch.sb3.common.target_range_stats`'s: the
        fraction of TD targets outside ``[v_min, v_max]``, their range and the rewards'
        return bounds.

        Args:
            losses: One 0-d loss per gradient step.
            targets: One ``(B, 1)`` TD target per step.
            entropy_sums: Sums over the taken actions' predicted distributions of their
                entropy, one per batch of steps; empty for a scalar head.
            rewards: The steps' ``(B, 1)`` rewards, concatenated.
            discounts: Their discounts, concatenated, or ``gamma``.
        """
        target_q = th.cat(targets)
        entropy = (
            th.stack(entropy_sums).sum() / target_q.shape[0]
            if entropy_sums
            else target_q.new_zeros(())
        )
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
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """Loss of one minibatch and the inputs of its diagnostics.

        Args:
            observations: Batch of ``B`` observations (tensor or dict of tensors).
            actions: ``(B, 1)`` actions taken.
            next_observations: Batch of next observations.
            rewards: ``(B, 1)`` (n-step) rewards.
            dones: ``(B, 1)`` terminal flags, time-limit truncations excluded.
            discounts: ``(B, 1)`` per-sample discounts or the float ``gamma``.

        Returns:
            ``(loss, TD targets (B, 1), detached logits (B, K) of the taken actions)``; the
            logits are ``None`` for the scalar losses. No host sync.
        """
        with th.no_grad():
            if self.loss == "c51":  # the greedy action's distribution is the target's
                q_net_target = cast(CategoricalQNetwork, self.q_net_target)
                next_logits = q_net_target.forward_logits(next_observations)  # (B, A, K)
                next_probs = q_net_target.probs_from_logits(next_logits)
                next_q = next_probs @ q_net_target.centers  # (B, A)
            else:  # on CPU, one pass without (B, A, K) probabilities for a categorical head
                next_q = self.q_net_target(next_observations)
            if self.double_q:
                next_actions = self.q_net(next_observations).argmax(dim=1, keepdim=True)
                next_value = next_q.gather(1, next_actions)  # (B, 1)
            else:
                next_value, next_actions = next_q.max(dim=1, keepdim=True)
            not_done = 1.0 - dones
            target_q = rewards + not_done * discounts * next_value  # (B, 1)
            if self.loss == "c51":
                k = self.num_bins
                greedy = next_probs.gather(1, next_actions.unsqueeze(-1).expand(-1, 1, k))
                target_probs = self._loss_fn.project(  # type: ignore[union-attr,operator]
                    greedy.squeeze(1), rewards, discounts, dones
                )

        if self.loss in SCALAR_LOSSES:
            current_q = self.q_net(observations).gather(1, actions.long())
            return _SCALAR_LOSS_FNS[self.loss](current_q, target_q), target_q, None

        q_net = cast(CategoricalQNetwork, self.q_net)  # the network of every other loss
        logits = q_net.forward_logits(observations)  # (B, A, K)
        b, a, k = logits.shape
        # the taken actions' rows of the (B * A, K) logits: a row copy whose backward adds
        # rows, where gather over (B, A, K) indexes element by element (about 40 us a step)
        rows = th.arange(0, b * a, a, device=logits.device) + actions.long().view(-1)
        current_logits = logits.reshape(b * a, k).index_select(0, rows)  # (B, K)
        if self.loss == "c51":
            loss = self._loss_fn(current_logits, target_probs)  # type: ignore[misc]
        elif self.loss == "mse_categorical":
            current_q = q_net.value_from_logits(current_logits)  # (B,)
            loss = torch_f.mse_loss(current_q, target_q.squeeze(-1))
        else:
            loss = self._loss_fn(current_logits, target_q)  # type: ignore[misc]
        return loss, target_q, current_logits.detach()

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

    def _clips_targets(self) -> bool:
        # the scalar losses regress on the raw TD targets: nothing is clipped
        return self.loss not in SCALAR_LOSSES

    def _excluded_save_params(self) -> list[str]:
        # The loss module is rebuilt from the saved hyper-parameters in _setup_model().
        return [*super()._excluded_save_params(), "_loss_fn", "_out_of_support"]
