from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch as th

pytest.importorskip("stable_baselines3")

from _sb3_common import DictEnv, collecting_logger
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from hlgauss_torch import CategoricalHead, HLGaussLoss
from hlgauss_torch.sb3 import (
    CategoricalContinuousCritic,
    HLGaussDQN,
    HLGaussPPO,
    HLGaussSAC,
)


def tiny_sac(env: Any = "Pendulum-v1", **kwargs: Any) -> HLGaussSAC:
    args: dict[str, Any] = dict(
        learning_starts=50, batch_size=16, buffer_size=1000, seed=0, v_min=-100.0, v_max=0.0
    )
    args.setdefault("policy_kwargs", dict(net_arch=[32]))
    args.update(kwargs)
    policy = args.pop("policy", "MlpPolicy")
    return HLGaussSAC(policy, env, num_bins=21, **args)


def test_is_a_sac_with_categorical_critics() -> None:
    model = tiny_sac()
    assert isinstance(model, SAC)
    critic = model.critic
    assert isinstance(critic, CategoricalContinuousCritic)
    obs, actions = th.randn(5, 3), th.rand(5, 1) * 2 - 1
    logits = critic.forward_logits(obs, actions)
    assert len(logits) == 2 and logits[0].shape == (5, 21)
    q = critic(obs, actions)
    centers = critic.heads[0].centers
    th.testing.assert_close(q[0], (logits[0].softmax(-1) * centers).sum(-1, keepdim=True))
    th.testing.assert_close(critic.q1_forward(obs, actions), q[0])
    th.testing.assert_close(centers, HLGaussLoss(-100.0, 0.0, 21).centers)
    for head in (*critic.heads, *model.critic_target.heads):
        assert isinstance(head, CategoricalHead)
        assert th.equal(head.centers, model._loss_fn.centers)  # type: ignore[union-attr]
    in_opt = {id(p) for g in critic.optimizer.param_groups for p in g["params"]}
    assert in_opt == {id(p) for p in critic.parameters()}


def test_learns_with_nstep_two_envs_and_logs() -> None:
    model = tiny_sac(make_vec_env("Pendulum-v1", n_envs=2, seed=0), n_steps=3)
    logger, keys = collecting_logger()
    model.set_logger(logger)
    model.learn(200, log_interval=1)
    model.logger.dump()  # no episode has ended yet (Pendulum lasts 200 steps)
    for key in ("critic_loss", "actor_loss", "ent_coef", "ent_coef_loss", "q_entropy"):
        assert np.isfinite(keys.values[f"train/{key}"]), key
    assert 0 <= keys.values["train/target_out_of_support"] <= 1


def test_multi_input_fixed_ent_coef() -> None:
    env = make_vec_env(lambda: DictEnv(continuous=True), n_envs=1, seed=0)
    model = tiny_sac(env, policy="MultiInputPolicy", ent_coef=0.1, v_min=0.0, v_max=20.0)
    model.learn(120)


def test_save_load_round_trip(tmp_path: Any) -> None:
    model = tiny_sac(sigma=3.0)
    model.learn(120)
    obs = np.stack([model.observation_space.sample() for _ in range(8)])
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "sac.zip")
    loaded = HLGaussSAC.load(tmp_path / "sac.zip")
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], before)
    for name in ("v_min", "v_max", "num_bins", "sigma", "sigma_ratio"):
        assert getattr(loaded, name) == getattr(model, name), name
    assert loaded._loss_fn.sigma == 3.0  # type: ignore[union-attr]
    assert evaluate_policy(loaded, make_vec_env("Pendulum-v1"), n_eval_episodes=1)[0] < 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(v_min=1.0, v_max=1.0), "v_min must be < v_max"),
        (dict(v_min=5.0, v_max=-5.0), "v_min must be < v_max"),
        (dict(num_bins=1), "num_bins"),
        (dict(num_bins=2.5), "num_bins"),
        (dict(sigma=-1.0), "sigma"),
        (dict(sigma=float("inf")), "sigma"),
        (dict(sigma_ratio=0.0), "sigma_ratio"),
        (dict(v_min=float("nan")), "v_min must be finite"),
        (dict(v_min=0.0, policy_kwargs=dict(v_min=1.0)), "v_min is given twice"),
    ],
)
def test_bad_arguments_raise_value_error(kwargs: dict[str, Any], match: str) -> None:
    # as HLGaussDQN and HLGaussPPO, naming the argument
    with pytest.raises((TypeError, ValueError), match=match):
        HLGaussSAC("MlpPolicy", "Pendulum-v1", **kwargs)
    for other, env in ((HLGaussDQN, "CartPole-v1"), (HLGaussPPO, "CartPole-v1")):
        with pytest.raises((TypeError, ValueError), match=match):
            other("MlpPolicy", env, **kwargs)


def test_an_sb3_policy_is_rejected_at_construction_and_on_setup() -> None:
    from stable_baselines3.sac.policies import SACPolicy

    with pytest.raises(TypeError, match="HLGaussSAC needs a CategoricalSACPolicy"):
        HLGaussSAC(SACPolicy, "Pendulum-v1")
    model = HLGaussSAC("MlpPolicy", "Pendulum-v1", buffer_size=100, _init_setup_model=False)
    model.policy_class = SACPolicy  # what load() would build from a foreign zip
    model.policy_kwargs = {}
    with pytest.raises(TypeError, match="HLGaussSAC needs a CategoricalSACPolicy"):
        model._setup_model()


def test_cnn_policy_learns_on_an_image_env() -> None:
    # SB3's FakeImageEnv with continuous actions; 36x36 uint8 images take NatureCNN.
    from stable_baselines3.common.envs import FakeImageEnv

    env = FakeImageEnv(screen_height=36, screen_width=36, n_channels=1, discrete=False)
    model = tiny_sac(env, policy="CnnPolicy", policy_kwargs=dict(net_arch=[16]))
    assert type(model.critic.features_extractor).__name__ == "NatureCNN"
    heads = model.critic.heads
    assert all(h.linear.out_features == 21 for h in heads)
    before = [h.linear.weight.detach().clone() for h in heads]
    model.learn(80)
    for head, weight in zip(heads, before):  # the categorical heads trained
        assert not th.equal(head.linear.weight, weight)
    assert isinstance(model.critic, CategoricalContinuousCritic)
    obs = env.observation_space.sample()
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)


def test_a_narrow_cast_keeps_the_centres_exact() -> None:
    model = tiny_sac()
    head = model.critic.heads[0]
    before = head.centers.clone()
    model.policy.half()
    assert head.centers.dtype == before.dtype and bool((head.centers == before).all())
