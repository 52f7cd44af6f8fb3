"""``HLGaussSAC``: SB3's SAC with categorical critics trained by HL-Gauss cross-entropy."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac import SAC
from torch import nn

from ... import functional as F
from ...heads import CategoricalHead
from ..common.out_of_support import target_range_stats
from ..common.support import (
    DEFAULT_SIGMA_RATIO,
    CategoricalAlgorithm,
    check_policy,
    resolve_support,
    support_is_automatic,
)
from .policies import (
    CategoricalContinuousCritic,
    CategoricalSACCnnPolicy,
    CategoricalSACMultiInputPolicy,
    CategoricalSACPolicy,
)

__all__ = ["HLGaussSAC"]

SelfHLGaussSAC = TypeVar("SelfHLGaussSAC", bound="HLGaussSAC")


class HLGaussSAC(CategoricalAlgorithm, SAC):
    """SAC whose critics are trained by classification (HL-Gauss cross-entropy).

    A subclass of SB3's ``SAC`` that accepts every ``SAC`` argument in the same place. Each
    critic outputs ``K`` logits over bins with edges ``linspace(v_min, v_max, K + 1)``; the soft
    TD target ``y = r + gamma_n (1 - done) (min_i Q_target_i(s', a') - alpha log pi(a'|s'))`` is
    built from the critics' expected values as in SB3, and each critic minimises the HL-Gauss
    cross-entropy against ``y`` (the sum over critics replaces SB3's ``0.5 * sum`` of MSEs). The
    actor loss uses the expected values, unchanged. Targets outside the support are clipped into
    it (``train/target_out_of_support``); a :meth:`train` call where more than 1 % are warns
    (:class:`~hlgauss_torch.sb3.OutOfSupportWarning`, on the model's 1st, 10th, 100th, ... such
    call) with their range and a suggested support; ``model.out_of_support`` holds the record
    (:class:`~hlgauss_torch.sb3.common.OutOfSupportMonitor`). The rewards' return bounds in the
    suggestion include the entropy bonus ``-gamma alpha log pi(a'|s')``.

    Logged as SB3's SAC (``critic_loss`` is now in nats) plus ``target_out_of_support``,
    ``target_min``, ``target_max`` (the targets' range) and ``q_entropy``, with one device
    sync per :meth:`train` call (SB3's SAC makes four per gradient step).

    The optimizers are SB3's (Adam) unless ``policy_kwargs`` chooses others.

    Args:
        policy: ``"MlpPolicy"``, ``"CnnPolicy"``, ``"MultiInputPolicy"`` or a policy class.
        env, learning_rate, ...: As in SB3's ``SAC``, same defaults.
        v_min: Lower end of the support in return units; here or in ``policy_kwargs``.
            Without ``v_min`` and ``v_max`` the model picks and grows its support itself
            (automatic support, see :class:`~hlgauss_torch.sb3.common.CategoricalAlgorithm`);
            with only one, the other is -10 or 10.
        v_max: Upper end.
        num_bins: Number of bins ``K >= 2`` (default 51); an automatic support starts with
            these.
        sigma: HL-Gauss standard deviation in return units (default ``sigma_ratio`` bins).
        sigma_ratio: ``sigma / bin_width`` (default 0.75).
        max_bins: The most bins an automatic support grows to (default ``5 * num_bins``).

    Raises:
        ValueError: At construction for ``v_min >= v_max``, ``num_bins < 2``, a non-positive
            ``sigma``/``sigma_ratio``, a support given differently in ``policy_kwargs`` and
            as an argument, or a ``max_bins`` below ``num_bins``.
        TypeError: For a policy class that is not a ``CategoricalSACPolicy``.

    References:
        Farebrother et al. 2024, arXiv 2403.03950. Haarnoja et al. 2018, arXiv 1801.01290.

    Examples:
        >>> from hlgauss_torch.sb3 import HLGaussSAC
        >>> model = HLGaussSAC(  # Pendulum's returns lie in about [-1700, 0]
        ...     "MlpPolicy", "Pendulum-v1", v_min=-1700.0, v_max=0.0, num_bins=101,
        ...     buffer_size=1_000, learning_starts=48, batch_size=32,
        ...     policy_kwargs=dict(net_arch=[64, 64]), seed=0,
        ... )
        >>> obs = model.policy.obs_to_tensor(model.env.reset())[0]
        >>> [logits.shape for logits in model.critic.forward_logits(obs, model.actor(obs))]
        [torch.Size([1, 101]), torch.Size([1, 101])]
        >>> model = model.learn(total_timesteps=64)  # 16 gradient steps after learning_starts
        >>> model.num_timesteps
        64
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": CategoricalSACPolicy,
        "CnnPolicy": CategoricalSACCnnPolicy,
        "MultiInputPolicy": CategoricalSACMultiInputPolicy,
    }
    policy: CategoricalSACPolicy
    critic: CategoricalContinuousCritic
    critic_target: CategoricalContinuousCritic
    loss = "hl_gauss"
    _targets_name = "soft TD targets"

    def __init__(
        self,
        policy: str | type[CategoricalSACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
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
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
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

    def _setup_model(self) -> None:
        super()._setup_model()
        check_policy(type(self).__name__, self.critic, CategoricalContinuousCritic)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Runs ``gradient_steps`` critic, actor and temperature updates.

        Follows stable-baselines3 2.9.2's ``SAC.train``, with the HL-Gauss cross-entropy of
        each critic as the critic loss and the statistics synced once per call.
        """
        replay = self.replay_buffer
        assert replay is not None
        self._pick_support(replay.rewards[: replay.buffer_size if replay.full else replay.pos])
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        # [ent_coef_loss, ent_coef, actor_loss, critic_loss, q_entropy]
        stats = th.zeros(5, device=self.device)
        zero = th.zeros((), device=self.device)
        # the soft TD targets and their rewards with the entropy bonus, reduced after the loop
        targets: list[th.Tensor] = []
        soft_rewards: list[th.Tensor] = []
        step_discounts: list[th.Tensor] = []
        for gradient_step in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            if self.use_sde:
                self.actor.reset_noise()

            actions_pi, log_prob = self.actor.action_log_prob(replay_data.observations)
            log_prob = log_prob.reshape(-1, 1)

            ent_coef_loss = None
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                assert isinstance(self.target_entropy, float)
                ent_coef_loss = -(
                    self.log_ent_coef * (log_prob + self.target_entropy).detach()
                ).mean()
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor

            with th.no_grad():
                next_actions, next_log_prob = self.actor.action_log_prob(
                    replay_data.next_observations
                )
                next_q_values = th.cat(
                    self.critic_target(replay_data.next_observations, next_actions), dim=1
                )
                next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
                next_q_values = next_q_values - ent_coef * next_log_prob.reshape(-1, 1)
                target_q_values = (
                    replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values
                )
                targets.append(target_q_values)
                soft_rewards.append(
                    replay_data.rewards - discounts * ent_coef * next_log_prob.reshape(-1, 1)
                )
                if isinstance(discounts, th.Tensor):
                    step_discounts.append(discounts)

            current_logits = self.critic.forward_logits(
                replay_data.observations, replay_data.actions
            )
            critic_loss = th.stack(
                [self._loss_fn(logits, target_q_values) for logits in current_logits]  # type: ignore[misc]
            ).sum()
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            q_values_pi = th.cat(self.critic(replay_data.observations, actions_pi), dim=1)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

            with th.no_grad():
                stats += th.stack(
                    (
                        zero if ent_coef_loss is None else ent_coef_loss.detach(),
                        ent_coef.reshape(()),
                        actor_loss.detach(),
                        critic_loss.detach(),
                        F.categorical_entropy(current_logits[0]).mean(),
                    )
                )

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if not targets:
            return
        target_stats = target_range_stats(
            th.cat(targets),
            th.cat(soft_rewards),
            th.cat(step_discounts) if step_discounts else self.gamma,
            self.v_min,
            self.v_max,
        )
        means = th.cat((stats / gradient_steps, target_stats)).tolist()  # the one sync
        ent_loss, ent, actor, critic, q_entropy, *range_stats = means
        self.logger.record("train/ent_coef", ent)
        self.logger.record("train/actor_loss", actor)
        self.logger.record("train/critic_loss", critic)
        self.logger.record("train/target_out_of_support", range_stats[0])
        self.logger.record("train/target_min", range_stats[1])
        self.logger.record("train/target_max", range_stats[2])
        self.logger.record("train/q_entropy", q_entropy)
        if self.ent_coef_optimizer is not None:
            self.logger.record("train/ent_coef_loss", ent_loss)
        last = replay_data
        with th.no_grad():
            range_stats = self._grow_to(
                range_stats,
                lambda: list(self.critic.forward_logits(last.observations, last.actions)),
            )
        self._out_of_support.update(range_stats, self.num_timesteps, self.logger)
        self._record_support()

    def _support_parts(
        self,
    ) -> tuple[CategoricalHead, list[nn.Module], list[th.optim.Optimizer]]:
        heads = self.critic.heads
        return heads[0], [*heads[1:], *self.critic_target.heads], [self.critic.optimizer]

    def learn(
        self: SelfHLGaussSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "HLGaussSAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfHLGaussSAC:
        """Trains for ``total_timesteps`` environment steps.

        Follows stable-baselines3 2.9.2's ``SAC.learn`` (its signature and defaults).
        """
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
