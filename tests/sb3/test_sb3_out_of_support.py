"""Targets outside the support: the warning, its suggestion and its rate limit."""

from __future__ import annotations

import math
import re
import warnings
from typing import Any

import gymnasium as gym
import pytest
import torch as th

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.logger import KVWriter, Logger, SeqWriter

from hlgauss_torch.sb3 import HLGaussDQN, HLGaussPPO, HLGaussSAC, OutOfSupportWarning
from hlgauss_torch.sb3.common import OutOfSupportMonitor, suggest_support
from hlgauss_torch.sb3.common.out_of_support import target_range_stats

CLIPPED = [0.4, 0.9, 10.9, 0.0, 100.0]  # 40 % outside [-10, 10]; returns bounded by [0, 100]


class MessageCollector(KVWriter, SeqWriter):
    """Logger output that keeps the text messages (``logger.warn``) and the last values."""

    def __init__(self) -> None:
        self.messages: list[str] = []
        self.values: dict[str, Any] = {}

    def write(
        self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0
    ) -> None:
        self.values.update(key_values)

    def write_sequence(self, sequence: list[str]) -> None:
        self.messages.append(" ".join(sequence))


def logged(model: Any, collector: MessageCollector, key: str) -> float:
    """The last value of ``key``, dumped or still pending."""
    pending = model.logger.name_to_value
    return float(pending[key] if key in pending else collector.values[key])


def suggested(message: str) -> tuple[float, float]:
    match = re.search(r"v_min=(-?[\d.e+]+), v_max=(-?[\d.e+]+)", message)
    assert match, message
    return float(match.group(1)), float(match.group(2))


def train_collecting(model: Any, steps: int) -> tuple[list[str], MessageCollector]:
    collector = MessageCollector()
    model.set_logger(Logger(folder=None, output_formats=[collector]))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(steps)
    return [str(w.message) for w in caught if w.category is OutOfSupportWarning], collector


def start_at_top_of_support(q_net: Any) -> None:
    """Puts every action's predicted distribution on the last bin: Q is about v_max."""
    head = q_net.head.linear
    with th.no_grad():
        head.weight.zero_()
        k, n_actions = q_net.head.num_bins, q_net.head.n_outputs
        head.bias.copy_(th.tensor([0.0] * (k - 1) + [30.0]).repeat(n_actions))


def cartpole_dqn_at_top_of_support(**support: float) -> HLGaussDQN:
    model = HLGaussDQN(
        "MlpPolicy",
        "CartPole-v1",
        learning_starts=32,
        batch_size=16,
        buffer_size=500,
        train_freq=8,
        learning_rate=1e-5,  # keeps the initial prediction for the few steps trained
        policy_kwargs=dict(net_arch=[16]),
        seed=0,
        **support,  # type: ignore[arg-type]
    )
    start_at_top_of_support(model.q_net)
    start_at_top_of_support(model.q_net_target)
    return model


def test_dqn_on_cartpole_with_the_papers_support_warns_and_suggests_the_returns_range() -> None:
    # Q at the top of [-10, 10] makes TD targets of 1 + 0.99 * 9.9 > 10, as training does
    model = cartpole_dqn_at_top_of_support(v_min=-10.0, v_max=10.0)
    messages, collector = train_collecting(model, 96)
    assert len(messages) == 1  # the 1st offending call, not the 2nd to 9th
    message = messages[0]
    assert "HLGaussDQN" in message and "[-10, 10]" in message
    v_min, v_max = suggested(message)
    assert v_min <= 0.0 and v_max >= 100.0  # CartPole's returns at gamma=0.99: [0, 100]
    assert v_max <= 110.0  # and not much more
    assert collector.messages == messages  # the SB3 logger gets it too
    assert logged(model, collector, "train/target_out_of_support") > 0.01
    assert logged(model, collector, "train/target_max") > 10.0
    # the same record, read from the model
    record = model.out_of_support
    assert record is not None and record.offending_calls >= 1
    assert record.target_range[1] == pytest.approx(logged(model, collector, "train/target_max"))
    assert record.target_range[1] > 10.0 and record.return_bounds == (0.0, 100.0)
    low, high = record.suggested_support  # later calls may widen the warned suggestion
    assert low <= v_min and high >= v_max and high <= 110.0


def test_dqn_with_a_support_that_covers_the_returns_does_not_warn() -> None:
    model = cartpole_dqn_at_top_of_support(v_min=0.0, v_max=100.0)
    messages, collector = train_collecting(model, 96)
    assert messages == [] and collector.messages == []
    assert logged(model, collector, "train/target_out_of_support") == 0.0


def test_scalar_losses_do_not_warn() -> None:  # they do not clip their targets
    model = HLGaussDQN("MlpPolicy", "CartPole-v1", loss="mse", v_min=0.0, v_max=0.5)
    model.learning_starts, model.train_freq = 32, model.train_freq._replace(frequency=8)
    messages, collector = train_collecting(model, 64)
    assert messages == []
    assert "train/target_out_of_support" not in collector.values  # SB3's DQN's keys
    assert model.out_of_support is None  # nothing was clipped to report


def test_ppo_on_cartpole_with_the_papers_support_warns_and_suggests_the_returns_range() -> None:
    model = HLGaussPPO(
        "MlpPolicy",
        "CartPole-v1",
        n_steps=128,
        batch_size=64,
        n_epochs=1,
        seed=0,
        gamma=0.99,
        v_min=-10.0,
        v_max=10.0,
    )
    messages, collector = train_collecting(model, 128)
    assert len(messages) == 1 and "HLGaussPPO" in messages[0]
    v_min, v_max = suggested(messages[0])
    assert v_min <= 0.0 and 100.0 <= v_max <= 110.0
    assert logged(model, collector, "train/target_max") > 10.0
    assert model.out_of_support is not None
    assert model.out_of_support.offending_calls == 1
    assert model.out_of_support.suggested_support == (v_min, v_max)

    well_sized = HLGaussPPO(
        "MlpPolicy", "CartPole-v1", n_steps=128, batch_size=64, n_epochs=1, seed=0, v_max=100.0
    )
    assert train_collecting(well_sized, 128)[0] == []


def test_sac_on_pendulum_with_the_papers_support_warns_and_suggests_the_returns_range() -> None:
    model = HLGaussSAC(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=32,
        batch_size=16,
        buffer_size=500,
        policy_kwargs=dict(net_arch=[16]),
        seed=0,
        v_min=-10.0,
        v_max=10.0,
    )
    messages, collector = train_collecting(model, 40)
    assert len(messages) == 1 and "HLGaussSAC" in messages[0]
    v_min, v_max = suggested(messages[0])
    # the worst sampled reward (Pendulum's start in -16.3 to about -10) received forever
    assert v_min <= -1000.0 and v_max >= 0.0
    assert logged(model, collector, "train/target_min") < -10.0
    assert model.out_of_support is not None
    assert model.out_of_support.target_range[0] < -10.0
    # it goes on recording after the warning: its suggestion covers the warned one
    low, high = model.out_of_support.suggested_support
    assert low <= v_min and high >= v_max


def test_the_warning_repeats_on_the_10th_and_100th_offending_call_only() -> None:
    monitor = OutOfSupportMonitor("HLGaussDQN", "TD targets", -10.0, 10.0)
    warned = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for call in range(1, 201):
            stats = CLIPPED if call % 2 else [0.005, 0.0, 10.04, 0.0, 100.0]  # 0.5 %: no
            if monitor.update(stats, num_timesteps=call) is not None:
                warned.append(call)
    assert warned == [1, 19, 199]  # the 1st, 10th and 100th call over 1 %
    assert len(caught) == 3


def test_each_model_has_its_own_rate_limit() -> None:
    # Python warns once per code location and text by default: two models with the same
    # message must still warn once each, and a third model's first warning is not swallowed
    monitors = [OutOfSupportMonitor("HLGaussDQN", "TD targets", -10.0, 10.0) for _ in range(3)]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        for monitor in monitors:
            monitor.update(CLIPPED, num_timesteps=1000)
            monitor.update(CLIPPED, num_timesteps=1000)  # rate-limited
    assert [w.category for w in caught] == [OutOfSupportWarning] * 3


def test_the_warning_can_be_silenced_by_its_class() -> None:
    monitor = OutOfSupportMonitor("HLGaussDQN", "TD targets", -10.0, 10.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.simplefilter("ignore", OutOfSupportWarning)
        monitor.update(CLIPPED, num_timesteps=1)
    assert caught == []


def test_target_range_stats() -> None:
    targets = th.tensor([[-12.0], [0.5], [3.0], [11.0]])
    rewards = th.tensor([[-1.0], [0.0], [2.0], [1.0]])
    discounts = th.tensor([[0.9], [0.9], [1.0], [0.99]])  # the third has no fixed point
    stats = target_range_stats(targets, rewards, discounts, -10.0, 10.0)
    th.testing.assert_close(stats, th.tensor([0.5, -12.0, 11.0, -10.0, 100.0]))
    positive = target_range_stats(targets, rewards.abs() + 1, 0.5, -20.0, 20.0)
    th.testing.assert_close(positive, th.tensor([0.0, -12.0, 11.0, 0.0, 6.0]))  # 0 included


@pytest.mark.parametrize(
    ("low", "high", "expected"),
    [(0.98, 99.3, (0.0, 100.0)), (-1627.3, -0.4, (-1700.0, 0.0)), (-0.034, 12.01, (-0.034, 13.0))],
)
def test_suggested_support_is_round_and_covers_the_range(
    low: float, high: float, expected: tuple[float, float]
) -> None:
    assert suggest_support(low, high) == expected


def test_dqn_monitor_is_rebuilt_on_load(tmp_path: Any) -> None:
    model = cartpole_dqn_at_top_of_support(v_min=-10.0, v_max=10.0)
    train_collecting(model, 96)
    assert model.out_of_support is not None and model.out_of_support.offending_calls >= 1
    model.save(tmp_path / "m")
    loaded = HLGaussDQN.load(tmp_path / "m")
    assert loaded.out_of_support is not None and loaded.out_of_support.offending_calls == 0
    assert (loaded.out_of_support.v_min, loaded.out_of_support.v_max) == (-10.0, 10.0)


def test_suggested_support_before_training_names_the_fix() -> None:
    record = HLGaussDQN("MlpPolicy", "CartPole-v1").out_of_support
    assert record is not None
    expected = r"HLGaussDQN has not recorded any finite TD targets.*learn\(\)"
    with pytest.raises(RuntimeError, match=expected):
        _ = record.suggested_support


class RewardAt(gym.Wrapper):
    """Replaces the reward of every step from ``start`` on with ``reward`` (e.g. NaN)."""

    def __init__(self, env: gym.Env, reward: float, start: int = 0) -> None:
        super().__init__(env)
        self.reward, self.start, self.t = reward, start, 0

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        return obs, self.reward if self.t > self.start else reward, terminated, truncated, info


@pytest.mark.parametrize("reward", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_dqn_trains_on_through_non_finite_rewards(reward: float) -> None:
    """As SB3's DQN does: the warning says the targets were not finite, and learn() goes on."""
    env = RewardAt(gym.make("CartPole-v1"), reward)
    model = HLGaussDQN(
        "MlpPolicy", env, learning_starts=16, batch_size=8, buffer_size=200, train_freq=4,
        policy_kwargs=dict(net_arch=[8]), seed=0,
    )  # fmt: skip
    messages, _ = train_collecting(model, 64)
    assert model.num_timesteps == 64
    assert messages and "not finite" in messages[0] and "Suggested" not in messages[0]
    record = model.out_of_support
    assert record is not None and record.offending_calls >= 1
    with pytest.raises(RuntimeError, match="has not recorded any finite TD targets"):
        _ = record.suggested_support


def test_sac_trains_on_through_nan_rewards() -> None:
    env = RewardAt(gym.make("Pendulum-v1"), math.nan)
    model = HLGaussSAC(
        "MlpPolicy", env, learning_starts=16, batch_size=8, buffer_size=200,
        policy_kwargs=dict(net_arch=[8]), seed=0,
    )  # fmt: skip
    # the first train() call, where the warning asked for a suggestion; after it the NaN
    # critic loss has made the actor NaN, which stops SB3's own SAC as well
    messages, _ = train_collecting(model, 17)
    assert model.num_timesteps == 17 and model._n_updates == 1
    assert messages and "not finite" in messages[0]


def test_the_suggestion_covers_the_finite_targets_when_some_are_not_finite() -> None:
    targets = th.tensor([[1.0], [math.nan], [30.0], [math.inf]])
    rewards = th.tensor([[1.0], [math.nan], [0.0], [math.inf]])
    stats = target_range_stats(targets, rewards, 0.9, -10.0, 10.0)
    th.testing.assert_close(stats, th.tensor([0.75, 1.0, 30.0, 0.0, 10.0]))
    monitor = OutOfSupportMonitor("HLGaussDQN", "TD targets", -10.0, 10.0)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        message = monitor.update(stats.tolist(), num_timesteps=100)
    assert message is not None and "v_min=0, v_max=30" in message
    assert monitor.suggested_support == (0.0, 30.0)


@pytest.mark.parametrize(
    ("low", "high", "expected"),
    [
        (0.0, 0.0, (-1.0, 1.0)),  # never an empty support
        (-0.0, 0.0, (-1.0, 1.0)),
        (-1e-320, 0.0, (-1e-320, 0.0)),  # subnormal: no ZeroDivisionError
        (0.0, 5e-324, (0.0, 5e-324)),
        (-1.7e308, 1.7e308, (-1.7e308, 1.7e308)),
        (-3.21e-9, 4.56e-7, (-3.3e-9, 4.6e-7)),
    ],
)
def test_suggested_support_is_never_empty_and_takes_any_finite_range(
    low: float, high: float, expected: tuple[float, float]
) -> None:
    got = suggest_support(low, high)
    assert got == expected
    assert got[0] < got[1] and got[0] <= min(low, 0.0) and got[1] >= max(high, 0.0)


@pytest.mark.parametrize(("low", "high"), [(math.nan, 1.0), (0.0, math.inf), (2.0, 1.0)])
def test_suggested_support_refuses_a_range_that_is_not_one(low: float, high: float) -> None:
    with pytest.raises(ValueError, match=r"low|high"):
        suggest_support(low, high)
