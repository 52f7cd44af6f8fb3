"""Automatic supports in HLGaussDQN, HLGaussPPO and HLGaussSAC: picked, grown, saved."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

from hlgauss_torch.growth import support_from_rewards
from hlgauss_torch.sb3 import HLGaussDQN, HLGaussPPO, HLGaussSAC, OutOfSupportWarning


class ScaledReward(gym.Wrapper):
    """Multiplies the rewards by ``scale``; optionally declares a ``reward_range``."""

    def __init__(
        self, env: gym.Env, scale: float, reward_range: tuple[float, float] | None = None
    ) -> None:
        super().__init__(env)
        self.scale = scale
        if reward_range is not None:
            self.reward_range = reward_range

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward) * self.scale, terminated, truncated, info


def cartpole(scale: float = 1.0, reward_range: tuple[float, float] | None = None) -> gym.Env:
    return ScaledReward(gym.make("CartPole-v1"), scale, reward_range)


def dqn(env: gym.Env | str = "CartPole-v1", **kwargs: Any) -> HLGaussDQN:
    args: dict[str, Any] = {"learning_starts": 64, "train_freq": 16, "seed": 0}
    return HLGaussDQN("MlpPolicy", env, **{**args, **kwargs})


def q_logits(model: HLGaussDQN, n: int = 16) -> th.Tensor:
    obs = th.as_tensor(
        np.random.default_rng(0).normal(size=(n, 4)), dtype=th.float32, device=model.device
    )
    with th.no_grad():
        return model.q_net.forward_logits(obs)


def q_values(model: HLGaussDQN, n: int = 16) -> th.Tensor:
    return model.q_net.head.value_from_logits(q_logits(model, n))


@pytest.fixture(autouse=True)
def _no_support_warnings_unless_asked() -> Iterator[None]:
    with warnings.catch_warnings():
        warnings.simplefilter("error", OutOfSupportWarning)
        yield


# ------------------------------------------------------------------------------------------
# the initial support
# ------------------------------------------------------------------------------------------


def test_dqn_without_support_arguments_picks_its_support_from_the_first_rollout() -> None:
    model = dqn()
    assert model.auto_support and model.support_history == []
    model.learn(80)  # the first train() call, at 64 steps
    expected = support_from_rewards(1.0, 1.0, 0.99, 51)  # CartPole: +1 a step
    assert (model.v_min, model.v_max) == pytest.approx(expected)
    assert model.num_bins == 51 and len(model.support_history) == 1
    assert model.support_history[0][1:3] == pytest.approx(expected)
    for head in (model.q_net.head, model.q_net_target.head):
        assert th.equal(head.centers, model._loss_fn.centers)
    logged = model.logger.name_to_value
    assert logged["train/support_min"] == pytest.approx(expected[0])
    assert logged["train/support_max"] == pytest.approx(expected[1])
    assert logged["train/support_bins"] == 51


@pytest.mark.parametrize("reward_range", [None, (-1.0, 1.0)])
def test_a_picked_support_saves_and_loads_exactly(tmp_path: Path, reward_range: Any) -> None:
    # the picked bounds are not float32 numbers: a loss rebuilt from the float32-rounded
    # v_min/v_max differed in the last bits from the saved heads, and load refused the model
    env = cartpole() if reward_range is None else cartpole(reward_range=reward_range)
    model = dqn(env)
    model.learn(80)
    model.save(tmp_path / "m")
    loaded = HLGaussDQN.load(tmp_path / "m")
    obs = th.as_tensor(np.random.default_rng(0).normal(size=(5, 4)), dtype=th.float32)
    assert th.equal(loaded.q_net(obs), model.q_net(obs))
    assert th.equal(loaded._loss_fn.centers, model._loss_fn.centers)


def test_a_finite_reward_range_sets_the_support_at_construction() -> None:
    model = dqn(cartpole(reward_range=(-1.0, 1.0)))
    expected = support_from_rewards(-1.0, 1.0, 0.99, 51)
    assert (model.v_min, model.v_max) == pytest.approx(expected)
    assert model.support_history == [(0, model.v_min, model.v_max, 51)]
    model.learn(80)  # not picked again from the rollout
    assert len(model.support_history) == 1


def test_subprocess_environments_without_a_reward_range_work() -> None:
    env = make_vec_env("CartPole-v1", n_envs=2, vec_env_cls=SubprocVecEnv)
    try:
        model = dqn(env)  # asking the workers for a missing reward_range killed them
        model.learn(80)
        assert (model.v_min, model.v_max) == pytest.approx(support_from_rewards(1.0, 1.0, 0.99, 51))
    finally:
        env.close()


def test_an_explicit_support_is_kept_and_warned_about() -> None:
    model = dqn(v_min=0.0, v_max=1.0)
    assert not model.auto_support
    with pytest.warns(OutOfSupportWarning):
        model.learn(400)
    assert (model.v_min, model.v_max, model.num_bins) == (0.0, 1.0, 51)
    assert model.support_history == []


# ------------------------------------------------------------------------------------------
# growth
# ------------------------------------------------------------------------------------------


def test_growth_inside_dqn_changes_no_prediction() -> None:
    model = dqn(v_min=0.0, v_max=100.0)
    model.learn(200)
    before = q_values(model)
    g = model.grow_support(below=3, above=7, logits=q_logits(model))
    assert (g.below, g.above, model.num_bins) == (3, 7, 61)
    assert model.v_max == pytest.approx(100.0 + 7 * 100.0 / 51, rel=1e-6)
    th.testing.assert_close(q_values(model), before, rtol=1e-6, atol=1e-5)
    assert th.equal(model.q_net_target.head.centers, model.q_net.head.centers)
    for p in model.q_net.head.parameters():
        assert any(p is q for group in model.policy.optimizer.param_groups for q in group["params"])
    model.learn(100)  # trains on: target updates, optimizer steps on the grown rows


def test_an_automatic_support_grows_when_targets_leave_it() -> None:
    # the environment claims rewards in [0, 0.01] but pays 1: the TD targets outgrow it
    model = dqn(cartpole(reward_range=(0.0, 0.01)), learning_rate=1e-3)
    first = (model.v_min, model.v_max)
    model.learn(1500)
    assert model.num_bins > 51 and model.v_max > first[1]
    assert model.v_min == pytest.approx(first[0])  # the lower end needed no growth
    assert len(model.support_history) >= 2
    widths = [(hi - lo) / k for _, lo, hi, k in model.support_history]
    assert widths == pytest.approx([widths[0]] * len(widths), rel=1e-5)  # same bin width
    assert model.logger.name_to_value["train/support_bins"] == model.num_bins
    heads = (model.q_net.head, model.q_net_target.head)
    assert all(h.num_bins == model.num_bins for h in heads)


def test_growth_stops_at_the_cap_and_warns() -> None:
    model = dqn(cartpole(reward_range=(0.0, 0.01)), learning_rate=1e-3, max_bins=56)
    with pytest.warns(OutOfSupportWarning):
        model.learn(1500)
    assert model.num_bins == 56


def test_a_cap_below_the_initial_bins_is_refused() -> None:
    with pytest.raises(ValueError, match="max_bins=40 is below the support's 51 bins"):
        dqn(max_bins=40)
    with pytest.raises(ValueError, match="max_bins=8 is below the support's 11 bins"):
        HLGaussPPO("MlpPolicy", "CartPole-v1", num_bins=11, max_bins=8)


def test_a_grown_model_saves_and_loads_on_its_grown_support(tmp_path: Path) -> None:
    model = dqn(cartpole(reward_range=(0.0, 0.01)), learning_rate=1e-3)
    model.learn(1500)
    assert model.num_bins > 51
    model.save(tmp_path / "grown")
    loaded = HLGaussDQN.load(tmp_path / "grown", env=cartpole(reward_range=(0.0, 0.01)))
    assert (loaded.v_min, loaded.v_max, loaded.num_bins) == (
        model.v_min,
        model.v_max,
        model.num_bins,
    )
    assert loaded.support_history == model.support_history
    assert loaded.auto_support and loaded.max_bins == model.max_bins
    assert loaded._loss_fn.support == model._loss_fn.support
    assert th.equal(q_values(loaded), q_values(model))
    loaded.learn(200)  # and trains on


# ------------------------------------------------------------------------------------------
# PPO and SAC
# ------------------------------------------------------------------------------------------


def test_ppo_picks_and_grows_its_support(tmp_path: Path) -> None:
    model = HLGaussPPO(
        "MlpPolicy", cartpole(reward_range=(0.0, 0.1)), n_steps=256, batch_size=64, seed=0
    )
    first = (model.v_min, model.v_max)
    model.learn(1024)
    assert model.num_bins > 51 and model.v_max > first[1]
    head = model.policy.value_net
    assert th.equal(head.centers, model._loss_fn.centers) and head.num_bins == model.num_bins
    model.save(tmp_path / "ppo")
    loaded = HLGaussPPO.load(tmp_path / "ppo")
    assert loaded.num_bins == model.num_bins and loaded.support_history == model.support_history
    obs = th.zeros(4, 4)
    with th.no_grad():
        assert th.equal(loaded.policy.predict_values(obs), model.policy.predict_values(obs))
    auto = HLGaussPPO("MlpPolicy", "CartPole-v1", n_steps=128, batch_size=64, seed=0)
    auto.learn(128)
    assert (auto.v_min, auto.v_max) == pytest.approx(support_from_rewards(1.0, 1.0, 0.99, 51))


def test_sac_picks_and_grows_its_support(tmp_path: Path) -> None:
    env = ScaledReward(gym.make("Pendulum-v1"), 1.0, reward_range=(-0.1, 0.0))
    model = HLGaussSAC("MlpPolicy", env, learning_starts=64, train_freq=16, seed=0, max_bins=1000)
    first = (model.v_min, model.v_max)
    model.learn(600)
    assert model.num_bins > 51 and model.v_min < first[0]
    heads = (*model.critic.heads, *model.critic_target.heads)
    assert all(th.equal(h.centers, model._loss_fn.centers) for h in heads)
    model.save(tmp_path / "sac")
    loaded = HLGaussSAC.load(tmp_path / "sac")
    assert loaded.num_bins == model.num_bins and loaded.support_history == model.support_history
    obs, act = th.zeros(4, 3), th.zeros(4, 1)
    with th.no_grad():
        for a, b in zip(loaded.critic(obs, act), model.critic(obs, act)):
            assert th.equal(a, b)
