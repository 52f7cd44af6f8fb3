from __future__ import annotations

import os
import re
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

pytest.importorskip("stable_baselines3")

from _helpers import HostSyncCounter
from _sb3_common import DictEnv, collecting_logger
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.dqn.policies import QNetwork

from hlgauss_torch import C51Loss, CategoricalHead, HLGaussLoss, TwoHotLoss
from hlgauss_torch import functional as F
from hlgauss_torch.sb3 import (
    LOSSES,
    CategoricalDQNPolicy,
    CategoricalQNetwork,
    HLGaussDQN,
    MinAtarCNN,
    cartpole_dqn_kwargs,
    minatar_dqn_kwargs,
    register_minatar_envs,
)
from hlgauss_torch.sb3.dqn import dqn as dqn_module

CATEGORICAL = ["hl_gauss", "two_hot", "c51"]
TINY: dict[str, Any] = dict(learning_starts=40, batch_size=16, buffer_size=1000, train_freq=4)
SMALL_NET: dict[str, Any] = dict(net_arch=[32])


def tiny_dqn(env: Any = "CartPole-v1", **kwargs: Any) -> HLGaussDQN:
    args: dict[str, Any] = dict(TINY, seed=0, v_min=0.0, v_max=50.0, num_bins=21)
    args.setdefault("policy_kwargs", dict(SMALL_NET))
    args.update(kwargs)
    policy = args.pop("policy", "MlpPolicy")
    return HLGaussDQN(policy, env, **args)


# ---------------------------------------------------------------------------------------------
# every loss and policy type learns a few hundred steps
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("loss", LOSSES)
def test_every_loss_learns_with_nstep_and_two_envs(loss: str) -> None:
    env = make_vec_env("CartPole-v1", n_envs=2, seed=0)
    model = tiny_dqn(env, loss=loss, n_steps=3, double_q=loss in ("hl_gauss", "c51"))
    logger, keys = collecting_logger()
    model.set_logger(logger)
    model.learn(300, log_interval=1)
    assert model.num_timesteps >= 300
    assert model.replay_buffer.n_steps == 3  # type: ignore[union-attr]
    assert keys.values["train/n_updates"] > 0
    assert np.isfinite(keys.values["train/loss"])
    if loss in CATEGORICAL:
        assert 0.0 <= keys.values["train/target_out_of_support"] <= 1.0
        assert 0.0 < keys.values["train/q_entropy"] <= np.log(21) + 1e-4
    else:  # SB3's DQN logs
        assert "train/q_entropy" not in keys.values
        assert "train/target_out_of_support" not in keys.values
    actions, _ = model.predict(env.reset(), deterministic=True)
    assert actions.shape == (2,)


def test_is_a_dqn_and_network_shapes() -> None:
    model = tiny_dqn(num_bins=11)
    assert isinstance(model, DQN)
    assert isinstance(model.q_net, CategoricalQNetwork)
    obs = th.randn(5, 4)
    logits = model.q_net.forward_logits(obs)
    assert logits.shape == (5, 2, 11)
    q = model.q_net(obs)
    assert q.shape == (5, 2)
    assert isinstance(model.q_net.head, CategoricalHead)
    expected = (logits.softmax(-1) * model.q_net.head.centers).sum(-1)
    th.testing.assert_close(q, expected)
    th.testing.assert_close(q, model.q_net.head.value_from_logits(logits))
    # bin centres of HL-Gauss are those of HLGaussLoss on the same range
    th.testing.assert_close(model.q_net.centers, HLGaussLoss(0.0, 50.0, 11).centers)
    assert model.policy.predict(obs.numpy(), deterministic=True)[0].tolist() == (
        q.argmax(1).tolist()
    )


@pytest.mark.parametrize(("loss", "cls"), [("two_hot", TwoHotLoss), ("c51", C51Loss)])
def test_atom_losses_use_atoms(loss: str, cls: type) -> None:
    model = tiny_dqn(loss=loss, num_bins=11)
    assert isinstance(model.policy.q_net, CategoricalQNetwork)
    th.testing.assert_close(model.q_net.centers, cls(0.0, 50.0, 11).centers)
    assert model.q_net.centers[0] == 0.0 and model.q_net.centers[-1] == 50.0  # atoms at the ends


@pytest.mark.parametrize("loss", ["mse", "huber"])
def test_scalar_losses_use_sb3s_q_network(loss: str) -> None:
    model = tiny_dqn(loss=loss)
    for q_net in (model.q_net, model.q_net_target):
        assert type(q_net) is QNetwork
    assert model.q_net(th.zeros(3, 4)).shape == (3, 2)
    assert model.out_of_support is None and model._loss_fn is None


def test_policy_builds_sb3s_network_without_centres_and_a_categorical_one_with_them() -> None:
    args = (spaces.Box(-1.0, 1.0, (4,)), spaces.Discrete(2), lambda _: 1e-3)
    assert type(CategoricalDQNPolicy(*args).q_net) is QNetwork
    centers = TwoHotLoss(0.0, 1.0, 5).centers
    policy = CategoricalDQNPolicy(*args, centers=centers)
    assert type(policy.q_net) is type(policy.q_net_target) is CategoricalQNetwork
    th.testing.assert_close(policy.q_net.head.centers, centers)
    assert policy._get_constructor_parameters()["centers"] is centers


def test_the_support_is_built_once_by_the_loss_and_handed_to_the_networks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Following num_bins from HLGaussDQN(...): one loss validates it, no centres are rebuilt."""
    from hlgauss_torch import support
    from hlgauss_torch.sb3.common import support as sb3_support

    checked_from: list[str] = []
    original_check = support.check_range

    def counting_check(*args: Any) -> None:
        checked_from.append(sys._getframe(1).f_code.co_filename)
        original_check(*args)

    for module in list(sys.modules.values()):
        if getattr(module, "check_range", None) is original_check:
            monkeypatch.setattr(module, "check_range", counting_check)
    built: list[Any] = []
    original_make = sb3_support.make_loss

    def counting_make(*args: Any, **kwargs: Any) -> Any:
        built.append(original_make(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(sb3_support, "make_loss", counting_make)
    model = tiny_dqn(loss="hl_gauss", num_bins=13)
    assert len(built) == 1 and built[0] is model._loss_fn
    assert checked_from and not any(f"{os.sep}sb3{os.sep}" in f for f in checked_from)
    assert model.policy_kwargs == SMALL_NET  # the centres are not saved as policy kwargs
    for q_net in (model.q_net, model.q_net_target):
        assert th.equal(q_net.head.centers, model._loss_fn.centers)  # type: ignore[union-attr]


def test_cnn_policy_on_minatar_is_one_line() -> None:
    pytest.importorskip("minatar")
    model = HLGaussDQN("CnnPolicy", "MinAtar/Breakout-v1", learning_starts=40, seed=0)
    assert isinstance(model.q_net.features_extractor, MinAtarCNN)
    assert model.q_net.net_arch == []
    model.learn(150)
    obs = model.env.reset()  # type: ignore[union-attr]
    assert obs.shape == (1, 10, 10, 4) and obs.dtype == bool
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (1,)


def test_minatar_cnn_layouts() -> None:
    from gymnasium import spaces

    last = MinAtarCNN(spaces.Box(0, 1, (10, 10, 10), dtype=bool))  # Seaquest: a tie
    assert last.channels_last
    first = MinAtarCNN(spaces.Box(0, 255, (4, 12, 12), dtype=np.uint8))
    assert not first.channels_last
    assert first(th.zeros(2, 4, 12, 12)).shape == (2, 128)
    with pytest.raises(ValueError, match="3-D Box"):
        MinAtarCNN(spaces.Box(0, 1, (4,)))


def test_default_cnn_extractor() -> None:
    from gymnasium import spaces
    from stable_baselines3.common.torch_layers import NatureCNN

    from hlgauss_torch.sb3 import default_cnn_extractor

    assert default_cnn_extractor(spaces.Box(0, 255, (4, 84, 84), np.uint8)) is NatureCNN
    assert default_cnn_extractor(spaces.Box(0, 255, (4, 20, 20), np.uint8)) is MinAtarCNN
    assert default_cnn_extractor(spaces.Box(0, 1, (10, 10, 6), bool)) is MinAtarCNN
    assert default_cnn_extractor(spaces.Box(-1.0, 1.0, (10, 10, 3))) is MinAtarCNN
    assert default_cnn_extractor(spaces.Box(-10.0, 10.0, (1, 36, 36))) is NatureCNN


def test_cnn_policy_keeps_sb3_refusal_to_normalise_a_float_image() -> None:
    from stable_baselines3.common.envs import FakeImageEnv
    from stable_baselines3.common.torch_layers import NatureCNN
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    def env() -> VecNormalize:  # float32 observations of a 36x36 image, as SB3's test
        return VecNormalize(
            DummyVecEnv(
                [lambda: FakeImageEnv(screen_height=36, screen_width=36, channel_first=True)]
            )
        )

    kwargs = dict(buffer_size=50, learning_starts=10, seed=0)
    with pytest.raises(AssertionError, match="NatureCNN"):
        HLGaussDQN("CnnPolicy", env(), **kwargs)  # type: ignore[arg-type]
    model = HLGaussDQN(
        "CnnPolicy",
        env(),
        policy_kwargs=dict(normalize_images=False, features_extractor_kwargs=dict(features_dim=8)),
        **kwargs,  # type: ignore[arg-type]
    )
    assert isinstance(model.q_net.features_extractor, NatureCNN)


def test_sb3_dqn_policy_is_rejected() -> None:
    from stable_baselines3.dqn.policies import DQNPolicy

    with pytest.raises(TypeError, match="CategoricalDQNPolicy"):
        HLGaussDQN(DQNPolicy, "CartPole-v1")


def test_minatar_cnn_with_plain_sb3_dqn() -> None:
    pytest.importorskip("minatar")
    register_minatar_envs()
    model = DQN(
        "CnnPolicy",
        "MinAtar/Freeway-v1",
        learning_starts=20,
        buffer_size=500,
        policy_kwargs=dict(features_extractor_class=MinAtarCNN, net_arch=[]),
    )
    model.learn(50)


def test_multi_input_policy_on_dict_env() -> None:
    env = make_vec_env(DictEnv, n_envs=2, seed=0)
    model = tiny_dqn(env, policy="MultiInputPolicy", loss="c51")
    model.learn(200)
    action, _ = model.predict(env.reset(), deterministic=True)
    assert action.shape == (2,)


# ---------------------------------------------------------------------------------------------
# the loss: compared with an independent computation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("loss", CATEGORICAL)
@pytest.mark.parametrize("double_q", [False, True])
def test_loss_matches_reference(loss: str, double_q: bool) -> None:
    model = tiny_dqn(loss=loss, num_bins=21, double_q=double_q)
    # make online and target nets differ so that double_q matters
    with th.no_grad():
        for p in model.q_net_target.parameters():
            p.add_(0.3 * th.randn_like(p))
    gen = th.Generator().manual_seed(0)
    b = 16
    obs, next_obs = th.randn(b, 4, generator=gen), th.randn(b, 4, generator=gen)
    actions = th.randint(0, 2, (b, 1), generator=gen)
    rewards = th.rand(b, 1, generator=gen) * 3
    dones = (th.rand(b, 1, generator=gen) < 0.3).float()
    discounts = 0.99 ** th.randint(1, 4, (b, 1), generator=gen).float()  # n-step discounts
    got, target_q, current = model._loss(obs, actions, next_obs, rewards, dones, discounts)
    entropy_sum = F.categorical_entropy(current).sum()
    _, entropy, oos, *_ = model._diagnostics(
        [got.detach()], [target_q], [entropy_sum], rewards, discounts
    )

    centers = model.q_net.centers
    with th.no_grad():
        next_logits = model.q_net_target.forward_logits(next_obs)
        next_q = (next_logits.softmax(-1) * centers).sum(-1)
        selector = model.q_net(next_obs) if double_q else next_q
        a_star = selector.argmax(1)
        rows = th.arange(b)
        target = rewards[:, 0] + (1 - dones[:, 0]) * discounts[:, 0] * next_q[rows, a_star]
    logits = model.q_net.forward_logits(obs)[rows, actions[:, 0]]
    if loss == "hl_gauss":
        ref = HLGaussLoss(0.0, 50.0, 21)(logits, target)
    elif loss == "two_hot":
        ref = TwoHotLoss(0.0, 50.0, 21)(logits, target)
    else:
        c51 = C51Loss(0.0, 50.0, 21)
        p_next = next_logits.softmax(-1)[rows, a_star]
        target_probs = c51.project(p_next, rewards, discounts, dones)
        ref = c51(logits, target_probs)
    th.testing.assert_close(got, ref)
    th.testing.assert_close(target_q.squeeze(-1), target)
    th.testing.assert_close(current, logits.detach())
    assert oos == pytest.approx(((target < 0) | (target > 50)).float().mean().item())
    probs = logits.softmax(-1)
    ref_entropy = -(probs * probs.log()).sum(-1).mean().item()
    assert entropy == pytest.approx(ref_entropy, rel=1.3e-6, abs=1e-5)  # assert_close's float32


def test_diagnostics_are_means_over_the_train_call() -> None:
    model = tiny_dqn(loss="hl_gauss", num_bins=21)
    gen = th.Generator().manual_seed(1)
    losses = [th.tensor(1.0), th.tensor(3.0)]
    targets = [th.tensor([[-1.0], [10.0]]), th.tensor([[20.0], [60.0], [51.0], [0.0]])]
    logits = [th.randn(2, 21, generator=gen), th.randn(4, 21, generator=gen)]
    sums = [F.categorical_entropy(x).sum() for x in logits]
    rewards = th.tensor([[1.0], [-0.5], [0.0], [0.25], [0.0], [0.0]])
    mean_loss, entropy, *target_stats = model._diagnostics(losses, targets, sums, rewards, 0.9)
    assert mean_loss == pytest.approx(2.0)
    oos, target_min, target_max, bound_min, bound_max = target_stats
    assert oos == pytest.approx(3 / 6)  # -1, 60 and 51 lie outside [0, 50]
    assert (target_min, target_max) == (-1.0, 60.0)
    assert (bound_min, bound_max) == pytest.approx((-5.0, 10.0))  # r / (1 - 0.9)
    probs = th.cat(logits).softmax(-1)
    assert entropy == pytest.approx(
        -(probs * probs.log()).sum(-1).mean().item(), rel=1.3e-6, abs=1e-5
    )


def test_many_gradient_steps_log_the_mean_entropy(monkeypatch: pytest.MonkeyPatch) -> None:
    """Past the chunk of steps whose logits are kept, the logged entropy is still the mean."""
    model = tiny_dqn(loss="hl_gauss")
    model.learn(100)  # fill the buffer
    seen: list[th.Tensor] = []
    original = model._loss

    def spy(*args: Any) -> Any:
        out = original(*args)
        seen.append(out[2])
        return out

    monkeypatch.setattr(model, "_loss", spy)
    th.manual_seed(0)
    model.train(gradient_steps=dqn_module._ENTROPY_CHUNK + 6, batch_size=8)
    expected = F.categorical_entropy(th.cat(seen)).mean().item()
    logged = model.logger.name_to_value["train/q_entropy"]
    assert len(seen) == dqn_module._ENTROPY_CHUNK + 6
    assert logged == pytest.approx(expected, rel=1.3e-6, abs=1e-5)


@pytest.mark.parametrize("n_steps", [1, 2])
def test_huber_is_sb3s_dqn_bit_for_bit(n_steps: int) -> None:
    """``loss="huber"``: SB3's network, optimizer and train(); same seed, same parameters."""
    kwargs: dict[str, Any] = dict(TINY, seed=0, n_steps=n_steps, policy_kwargs=dict(SMALL_NET))
    reference = DQN("MlpPolicy", "CartPole-v1", **kwargs)
    reference.learn(300)
    model = HLGaussDQN("MlpPolicy", "CartPole-v1", loss="huber", **kwargs)
    assert type(model.policy.optimizer) is type(reference.policy.optimizer)
    assert model.policy.optimizer.defaults == reference.policy.optimizer.defaults
    model.learn(300)
    ours = model.policy.state_dict()
    assert ours.keys() == reference.policy.state_dict().keys()
    for name, value in reference.policy.state_dict().items():
        assert th.equal(ours[name], value), name


def test_mse_is_sb3s_dqn_train_with_only_the_loss_line_changed() -> None:
    from stable_baselines3.dqn.dqn import DQN as SB3DQN
    from test_sb3_upstream import normalized_source

    def lines(method: Any) -> list[str]:  # without trailing comments (lint directives)
        return [re.sub(r"\s+#.*$", "", line) for line in normalized_source(method).splitlines()]

    ours, theirs = lines(HLGaussDQN._train_mse), lines(SB3DQN.train)
    changed = [(a, b) for a, b in zip(ours[1:], theirs[1:]) if a != b]
    assert len(ours) == len(theirs)
    assert changed == [
        (
            "loss = F.mse_loss(current_q_values, target_q_values)",
            "loss = F.smooth_l1_loss(current_q_values, target_q_values)",
        )
    ]
    assert ours[0].startswith("def _train_mse(") and theirs[0].startswith("def train(")


def test_mse_trains_as_sb3s_dqn_on_the_squared_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """With SB3's loss line swapped for the squared error, SB3's DQN gives the same parameters."""
    import stable_baselines3.dqn.dqn as sb3_dqn

    kwargs: dict[str, Any] = dict(TINY, seed=0, policy_kwargs=dict(SMALL_NET))
    model = HLGaussDQN("MlpPolicy", "CartPole-v1", loss="mse", **kwargs).learn(300)
    monkeypatch.setattr(sb3_dqn.F, "smooth_l1_loss", th.nn.functional.mse_loss)
    reference = DQN("MlpPolicy", "CartPole-v1", **kwargs).learn(300)
    for name, value in reference.policy.state_dict().items():
        assert th.equal(model.policy.state_dict()[name], value), name


def test_the_optimizer_is_sb3s_unless_the_policy_kwargs_choose_another() -> None:
    model = tiny_dqn(loss="hl_gauss")
    reference = DQN("MlpPolicy", "CartPole-v1", **TINY)
    assert model.policy.optimizer.defaults == reference.policy.optimizer.defaults
    assert "optimizer_kwargs" not in model.policy_kwargs
    net = dict(SMALL_NET, optimizer_class=th.optim.RMSprop, optimizer_kwargs={"alpha": 0.9})
    chosen = tiny_dqn(loss="hl_gauss", policy_kwargs=net)
    assert isinstance(chosen.policy.optimizer, th.optim.RMSprop)
    assert chosen.policy.optimizer.defaults["alpha"] == 0.9


def test_terminal_targets_are_rewards() -> None:
    model = tiny_dqn(loss="hl_gauss", num_bins=21)
    obs = th.randn(8, 4)
    actions = th.zeros(8, 1, dtype=th.long)
    rewards = th.linspace(1.0, 40.0, 8).unsqueeze(-1)
    got, _, _ = model._loss(obs, actions, obs, rewards, th.ones(8, 1), 0.99)
    ref = HLGaussLoss(0.0, 50.0, 21)(model.q_net.forward_logits(obs)[:, 0], rewards)
    th.testing.assert_close(got, ref)


def test_no_host_sync_per_gradient_step() -> None:
    """Counts the host reads (``_helpers.HOST_READS``) made from hlgauss_torch's code during
    train(): one a call (its logging), none a gradient step.

    The native kernels' code is left out: it runs on CPU tensors only, where reading a scalar
    (the upstream gradient) is no device sync.
    """
    model = tiny_dqn(loss="hl_gauss")
    model.learn(100)  # fill the buffer
    with HostSyncCounter() as syncs:
        model.train(gradient_steps=2, batch_size=16)
        few = syncs.count
        syncs.reset()
        model.train(gradient_steps=20, batch_size=16)
    assert syncs.count == few <= 1, syncs.calls


# ---------------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------------


def test_unknown_loss_names_the_choices() -> None:
    choices = r"loss must be one of 'hl_gauss', 'two_hot', 'c51', 'mse', 'huber'"
    with pytest.raises(ValueError, match=choices):
        HLGaussDQN("MlpPolicy", "CartPole-v1", loss="mse_categorical")  # type: ignore[arg-type]


@pytest.mark.parametrize("loss", ["mse", "huber"])
def test_double_q_with_a_scalar_loss_names_the_fix(loss: str) -> None:
    with pytest.raises(ValueError, match=r"double_q=True needs a categorical loss.*'hl_gauss'"):
        HLGaussDQN("MlpPolicy", "CartPole-v1", loss=loss, double_q=True)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(v_min=1.0, v_max=1.0),
        dict(v_min=5.0, v_max=-5.0),
        dict(num_bins=1),
        dict(num_bins=2.5),
        dict(sigma=-1.0),
        dict(sigma_ratio=0.0),
        dict(v_min=float("nan")),
        dict(v_min=0.0, policy_kwargs=dict(v_min=1.0)),
        dict(policy_kwargs=dict(centers=th.zeros(3))),
    ],
)
def test_bad_arguments_raise_an_error_naming_the_argument(kwargs: dict[str, Any]) -> None:
    names = [k for k in kwargs if k != "policy_kwargs"] or list(kwargs["policy_kwargs"])
    with pytest.raises((TypeError, ValueError), match="|".join(names)):
        HLGaussDQN("MlpPolicy", "CartPole-v1", **kwargs)


def test_support_from_policy_kwargs_and_defaults() -> None:
    model = HLGaussDQN("MlpPolicy", "CartPole-v1", policy_kwargs=dict(v_min=-1.0, v_max=3.0))
    assert (model.v_min, model.v_max, model.num_bins) == (-1.0, 3.0, 51)
    assert model.policy_kwargs == {}  # the support moved out of them
    assert model.q_net.centers[0] > -1.0 and model.q_net.centers[-1] < 3.0
    default = HLGaussDQN("MlpPolicy", "CartPole-v1")
    assert (default.v_min, default.v_max, default.num_bins, default.sigma_ratio) == (
        -10.0,
        10.0,
        51,
        0.75,
    )
    assert default._loss_fn.sigma == pytest.approx(0.75 * 20 / 51)  # type: ignore[union-attr]


# ---------------------------------------------------------------------------------------------
# save / load, callbacks, evaluate_policy, progress bar, tensorboard
# ---------------------------------------------------------------------------------------------


# SB3 warns on load that n_steps is "ignored" for the saved NStepReplayBuffer, but the saved
# replay_buffer_kwargs carry n_steps: the loaded buffer is n-step (asserted below). Plain DQN too.
@pytest.mark.filterwarnings("ignore:`n_steps=2` is ignored")
@pytest.mark.parametrize("loss", LOSSES)
def test_save_load_round_trip(loss: str, tmp_path: Any) -> None:
    model = tiny_dqn(
        loss=loss,
        num_bins=17,
        v_min=-2.0,
        v_max=30.0,
        sigma=1.25,
        double_q=loss in CATEGORICAL,
        n_steps=2,
    )
    model.learn(200)
    obs = np.stack([model.observation_space.sample() for _ in range(32)])
    before, _ = model.predict(obs, deterministic=True)
    path = tmp_path / "model.zip"
    model.save(path)
    loaded = HLGaussDQN.load(path)
    after, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(before, after)
    for name in ("loss", "v_min", "v_max", "num_bins", "sigma", "sigma_ratio", "double_q"):
        assert getattr(loaded, name) == getattr(model, name), name
    assert loaded.n_steps == 2
    assert type(loaded.q_net) is type(model.q_net)
    assert loaded.policy_kwargs == model.policy_kwargs == SMALL_NET
    th.testing.assert_close(loaded.q_net(th.as_tensor(obs)), model.q_net(th.as_tensor(obs)))
    if loss in CATEGORICAL:
        th.testing.assert_close(
            loaded.q_net.forward_logits(th.as_tensor(obs)),
            model.q_net.forward_logits(th.as_tensor(obs)),
        )
    if loss == "hl_gauss":
        assert loaded._loss_fn.sigma == 1.25  # type: ignore[union-attr]
        th.testing.assert_close(loaded.q_net.centers, model._loss_fn.centers)  # type: ignore[union-attr]
    loaded.set_env(make_vec_env("CartPole-v1", n_envs=1))
    loaded.learn(60, reset_num_timesteps=False)  # training resumes
    assert loaded.replay_buffer.n_steps == 2  # type: ignore[union-attr]


class CountingCallback(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def _on_step(self) -> bool:
        self.calls += 1
        return True


def test_callbacks_evaluate_policy_and_progress_bar() -> None:
    model = tiny_dqn()
    counter = CountingCallback()
    eval_cb = EvalCallback(Monitor(gym.make("CartPole-v1")), eval_freq=100, n_eval_episodes=2)
    model.learn(200, callback=[counter, eval_cb], progress_bar=True)
    assert counter.calls == 200
    assert eval_cb.last_mean_reward > 0
    mean, std = evaluate_policy(model, model.get_env(), n_eval_episodes=3)  # type: ignore[arg-type]
    assert mean > 0 and std >= 0


def test_tensorboard_logging(tmp_path: Any) -> None:
    pytest.importorskip("tensorboard")
    model = tiny_dqn(tensorboard_log=str(tmp_path))
    model.learn(150, tb_log_name="run")
    assert list(tmp_path.glob("run_*/events.out.tfevents.*"))


# ---------------------------------------------------------------------------------------------
# it learns
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_hlgauss_dqn_learns_cartpole() -> None:
    """rl-zoo3's CartPole DQN settings, shortened; random play scores about 22."""
    th.manual_seed(0)
    model = HLGaussDQN(
        "MlpPolicy",
        "CartPole-v1",
        seed=0,
        **cartpole_dqn_kwargs(),
    )
    model.learn(8_000)
    mean, _ = evaluate_policy(model, Monitor(gym.make("CartPole-v1")), n_eval_episodes=10)
    assert mean > 80, mean


def test_a_narrow_cast_keeps_the_centres_exact() -> None:
    model = tiny_dqn(v_max=50.3)
    before = model.q_net.centers.clone()
    model.policy.to(th.bfloat16)
    for net in (model.q_net, model.q_net_target):
        assert net.centers.dtype == th.float32 and th.equal(net.centers, before)


@pytest.mark.parametrize("recipe", [cartpole_dqn_kwargs, minatar_dqn_kwargs])
@pytest.mark.parametrize("loss", ["", "HL-Gauss", "mse_categorical"])
def test_recipes_refuse_an_unknown_loss_naming_the_choices(recipe: Any, loss: str) -> None:
    with pytest.raises(ValueError, match="loss must be one of 'hl_gauss', 'two_hot', 'c51'"):
        recipe(loss)


@pytest.mark.parametrize("recipe", [cartpole_dqn_kwargs, minatar_dqn_kwargs])
def test_recipes_give_every_loss_and_default_to_the_recommended_one(recipe: Any) -> None:
    from hlgauss_torch.sb3.common.hyperparams import RECOMMENDED_LOSS

    setting = "cartpole" if recipe is cartpole_dqn_kwargs else "minatar"
    assert recipe()["loss"] == RECOMMENDED_LOSS[setting] == recipe(None)["loss"]
    for loss in LOSSES:
        assert recipe(loss)["loss"] == loss
        assert (
            recipe(loss, tuned=False)["learning_rate"]
            == recipe("mse", tuned=False)["learning_rate"]
        )


@pytest.mark.parametrize("recipe", [cartpole_dqn_kwargs, minatar_dqn_kwargs])
def test_recipes_train_with_fused_adam_the_optimizer_their_evidence_used(recipe: Any) -> None:
    kwargs = recipe()
    assert kwargs["policy_kwargs"]["optimizer_kwargs"] == {"fused": True}
    if recipe is cartpole_dqn_kwargs:
        model = HLGaussDQN("MlpPolicy", "CartPole-v1", **kwargs)
        assert model.policy.optimizer.defaults["fused"] is True
        assert model.policy.net_arch == [256, 256]
