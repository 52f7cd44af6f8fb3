from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th

pytest.importorskip("stable_baselines3")

from _sb3_common import DictEnv, collecting_logger
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from hlgauss_torch import CategoricalHead, HLGaussLoss
from hlgauss_torch.sb3 import (
    CategoricalActorCriticPolicy,
    HLGaussPPO,
    MinAtarCNN,
)

TINY: dict[str, Any] = dict(n_steps=32, batch_size=32, n_epochs=2, seed=0)


def tiny_ppo(env: Any = "CartPole-v1", **kwargs: Any) -> HLGaussPPO:
    args: dict[str, Any] = dict(TINY, v_min=0.0, v_max=50.0, num_bins=21)
    args.setdefault("policy_kwargs", dict(net_arch=[32]))
    args.update(kwargs)
    policy = args.pop("policy", "MlpPolicy")
    return HLGaussPPO(policy, env, **args)


def test_is_a_ppo_with_categorical_critic() -> None:
    model = tiny_ppo()
    assert isinstance(model, PPO)
    policy = model.policy
    assert isinstance(policy, CategoricalActorCriticPolicy)
    assert isinstance(policy.value_net, CategoricalHead)
    obs = th.randn(6, 4)
    logits = policy.forward_value_logits(obs)
    assert logits.shape == (6, 21)
    expected = (logits.softmax(-1) * policy.value_net.centers).sum(-1, keepdim=True)
    th.testing.assert_close(policy.predict_values(obs), expected)
    actions = th.randint(0, 2, (6,))
    values, log_prob, _ = policy.evaluate_actions(obs, actions)
    th.testing.assert_close(values, expected)
    _, values_fwd, _ = policy(obs)
    th.testing.assert_close(values_fwd, expected)
    logits2, log_prob2, _ = policy.evaluate_actions_with_logits(obs, actions)
    th.testing.assert_close(logits2, logits)
    th.testing.assert_close(log_prob2, log_prob)
    th.testing.assert_close(policy.value_net.centers, HLGaussLoss(0.0, 50.0, 21).centers)
    assert th.equal(policy.value_net.centers, model._loss_fn.centers)  # type: ignore[union-attr]
    th.testing.assert_close(expected, policy.value_net.value_from_logits(logits).unsqueeze(-1))


def test_optimizer_covers_every_parameter_and_the_new_head() -> None:
    policy = tiny_ppo().policy
    in_optimizer = {id(p) for group in policy.optimizer.param_groups for p in group["params"]}
    assert in_optimizer == {id(p) for p in policy.parameters()}
    assert id(policy.value_net.linear.weight) in in_optimizer
    assert policy.value_net.linear.out_features == 21


@pytest.mark.parametrize("clip_range_vf", [None, 0.5])
def test_learns_with_two_envs(clip_range_vf: float | None) -> None:
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0)
    model = tiny_ppo(env, clip_range_vf=clip_range_vf)
    logger, keys = collecting_logger()
    model.set_logger(logger)
    before = [p.detach().clone() for p in model.policy.value_net.parameters()]
    model.learn(192)
    after = list(model.policy.value_net.parameters())
    assert any(not th.equal(a, b) for a, b in zip(before, after))  # the head is trained
    values = keys.values
    for key in (
        "train/value_loss",
        "train/policy_gradient_loss",
        "train/entropy_loss",
        "train/approx_kl",
        "train/clip_fraction",
        "train/loss",
        "train/explained_variance",
        "train/target_out_of_support",
        "train/value_entropy",
        "train/n_updates",
    ):
        assert key in values, key
        assert np.isfinite(values[key]), key
    assert 0 < values["train/value_loss"] < 2 * np.log(21)
    if clip_range_vf is None:
        assert "train/value_clip_fraction" not in values
    else:
        assert values["train/clip_range_vf"] == 0.5
        assert 0.0 <= values["train/value_clip_fraction"] <= 1.0


def test_clip_range_vf_masks_moved_values() -> None:
    """A tiny clip range leaves (almost) every sample without value gradient after one step."""
    model = tiny_ppo(clip_range_vf=1e-6, n_epochs=4, learning_rate=1e-2)
    logger, keys = collecting_logger()
    model.set_logger(logger)
    model.learn(64)
    assert keys.values["train/value_clip_fraction"] > 0.4


def test_bad_clip_range_vf_and_support_raise() -> None:
    with pytest.raises(ValueError, match="clip_range_vf"):
        HLGaussPPO("MlpPolicy", "CartPole-v1", clip_range_vf=-1.0)
    with pytest.raises(ValueError):
        HLGaussPPO("MlpPolicy", "CartPole-v1", v_min=3.0, v_max=1.0)
    with pytest.raises(ValueError):
        HLGaussPPO("MlpPolicy", "CartPole-v1", num_bins=1)
    with pytest.raises(ValueError):
        HLGaussPPO("MlpPolicy", "CartPole-v1", v_max=5.0, policy_kwargs=dict(v_max=6.0))


def test_sb3_policy_is_rejected() -> None:
    from stable_baselines3.common.policies import ActorCriticPolicy

    with pytest.raises(TypeError, match="CategoricalActorCriticPolicy"):
        HLGaussPPO(ActorCriticPolicy, "CartPole-v1")


def test_target_kl_early_stopping() -> None:
    model = tiny_ppo(target_kl=1e-9, n_epochs=5, learning_rate=1e-2)
    model.learn(64)
    assert model._n_updates < 5


def test_cnn_policy_on_minatar() -> None:
    pytest.importorskip("minatar")
    model = HLGaussPPO("CnnPolicy", "MinAtar/Breakout-v1", **TINY)
    assert isinstance(model.policy.features_extractor, MinAtarCNN)
    model.learn(64)


def test_multi_input_policy_and_continuous_actions() -> None:
    model = tiny_ppo(make_vec_env(DictEnv, n_envs=2, seed=0), policy="MultiInputPolicy")
    model.learn(64)
    env = make_vec_env(lambda: DictEnv(continuous=True), n_envs=1, seed=0)
    model = tiny_ppo(env, policy="MultiInputPolicy")
    assert hasattr(model.policy, "log_std")
    model.learn(64)
    model = tiny_ppo("Pendulum-v1", v_min=-200.0, v_max=0.0)
    model.learn(64)


def test_separate_feature_extractors() -> None:
    model = tiny_ppo(policy_kwargs=dict(net_arch=[16], share_features_extractor=False))
    model.learn(64)
    obs = th.randn(3, 4)
    values, _, _ = model.policy.evaluate_actions(obs, th.zeros(3, dtype=th.long))
    th.testing.assert_close(values, model.policy.predict_values(obs))


def test_save_load_round_trip(tmp_path: Any) -> None:
    model = tiny_ppo(v_min=-5.0, v_max=40.0, num_bins=13, sigma=2.0, clip_range_vf=1.0)
    model.learn(64)
    obs = np.stack([model.observation_space.sample() for _ in range(16)])
    before, _ = model.predict(obs, deterministic=True)
    path = tmp_path / "ppo.zip"
    model.save(path)
    loaded = HLGaussPPO.load(path)
    after, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(before, after)
    th.testing.assert_close(
        loaded.policy.predict_values(th.as_tensor(obs)),
        model.policy.predict_values(th.as_tensor(obs)),
    )
    for name in ("v_min", "v_max", "num_bins", "sigma", "sigma_ratio", "n_steps", "batch_size"):
        assert getattr(loaded, name) == getattr(model, name), name
    assert loaded._loss_fn.sigma == 2.0  # type: ignore[union-attr]
    assert loaded.policy_kwargs == model.policy_kwargs == dict(net_arch=[32])
    assert loaded.clip_range_vf(1.0) == 1.0  # type: ignore[operator,misc]
    loaded.set_env(make_vec_env("CartPole-v1", n_envs=1))
    loaded.learn(32, reset_num_timesteps=False)


class CountingCallback(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def _on_step(self) -> bool:
        self.calls += 1
        return True


def test_callbacks_evaluate_policy_progress_bar_and_tensorboard(tmp_path: Any) -> None:
    counter = CountingCallback()
    eval_cb = EvalCallback(Monitor(gym.make("CartPole-v1")), eval_freq=32, n_eval_episodes=2)
    model = tiny_ppo()
    model.learn(64, callback=[counter, eval_cb], progress_bar=True)
    assert counter.calls == 64
    assert eval_cb.last_mean_reward > 0
    mean, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=2)  # type: ignore[arg-type]
    assert mean > 0
    pytest.importorskip("tensorboard")
    model = tiny_ppo(tensorboard_log=str(tmp_path))
    model.learn(64, tb_log_name="ppo")
    assert list(tmp_path.glob("ppo_*/events.out.tfevents.*"))


def test_a_narrow_cast_keeps_the_centres_exact() -> None:
    model = tiny_ppo(v_max=50.3)
    head = model.policy.value_net
    before = head.centers.clone()
    model.policy.half()
    assert head.centers.dtype == th.float32 and th.equal(head.centers, before)
    assert head.linear.weight.dtype == th.float16
