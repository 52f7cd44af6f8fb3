"""Saved models round-trip, and a model is never loaded onto another support than it was saved on.

``load`` rebuilds the loss from the saved hyper-parameters; ``custom_objects`` can change them.
A network trained on one support (C51's atoms, say) read out on another (HL-Gauss's bin
midpoints) would be silently inconsistent, so ``load`` refuses it and says how to load it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

pytest.importorskip("stable_baselines3")

from hlgauss_torch.sb3 import HLGaussDQN, HLGaussPPO, HLGaussSAC

REFUSED = r"trained on another support.*custom_objects"


def dqn(loss: str = "c51", **kwargs: Any) -> HLGaussDQN:
    args: dict[str, Any] = dict(
        learning_starts=32, batch_size=16, buffer_size=500, train_freq=4, seed=0,
        v_min=0.0, v_max=50.0, num_bins=21, policy_kwargs=dict(net_arch=[16]),
    )  # fmt: skip
    args.update(kwargs)
    return HLGaussDQN("MlpPolicy", "CartPole-v1", loss=loss, **args)  # type: ignore[arg-type]


def ppo(**kwargs: Any) -> HLGaussPPO:
    args: dict[str, Any] = dict(n_steps=32, batch_size=32, n_epochs=1, seed=0, v_min=0.0)
    args.update(v_max=50.0, num_bins=21, policy_kwargs=dict(net_arch=[16]), **kwargs)
    return HLGaussPPO("MlpPolicy", "CartPole-v1", **args)


def sac(**kwargs: Any) -> HLGaussSAC:
    args: dict[str, Any] = dict(learning_starts=16, batch_size=8, buffer_size=100, seed=0)
    args.update(v_min=-100.0, v_max=0.0, num_bins=21, policy_kwargs=dict(net_arch=[16]), **kwargs)
    return HLGaussSAC("MlpPolicy", "Pendulum-v1", **args)


MODELS = {"dqn": (dqn, 64), "ppo": (ppo, 32), "sac": (sac, 24)}


@pytest.mark.parametrize("name", list(MODELS))
def test_a_saved_model_loads_with_the_same_predictions(name: str, tmp_path: Path) -> None:
    make, steps = MODELS[name]
    model = make().learn(steps)
    obs = np.stack([model.observation_space.sample() for _ in range(16)])
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "m.zip")
    loaded = type(model).load(tmp_path / "m.zip")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], before)
    saved, restored = model.policy.state_dict(), loaded.policy.state_dict()
    assert saved.keys() == restored.keys()
    for key, value in saved.items():
        assert th.equal(restored[key], value), key
    assert loaded.policy_kwargs == model.policy_kwargs  # no centres among them


@pytest.mark.parametrize(
    "custom_objects",
    [{"loss": "hl_gauss"}, {"v_max": 60.0}, {"num_bins": 11}],
    ids=["c51-as-hl_gauss", "v_max", "num_bins"],
)
def test_a_dqn_is_not_loaded_onto_another_support(custom_objects: Any, tmp_path: Path) -> None:
    dqn("c51").learn(64).save(tmp_path / "c51.zip")
    with pytest.raises(RuntimeError, match=REFUSED):
        HLGaussDQN.load(tmp_path / "c51.zip", custom_objects=custom_objects)


def test_a_dqn_loads_onto_the_same_support_under_another_loss(tmp_path: Path) -> None:
    # Two-Hot and C51 share their atoms: the same network, trained on by another loss
    model = dqn("c51").learn(64)
    model.save(tmp_path / "c51.zip")
    loaded = HLGaussDQN.load(tmp_path / "c51.zip", custom_objects={"loss": "two_hot"})
    assert loaded.loss == "two_hot"
    obs = th.as_tensor(np.stack([model.observation_space.sample() for _ in range(8)]))
    th.testing.assert_close(loaded.q_net(obs), model.q_net(obs))


@pytest.mark.parametrize("name", ["ppo", "sac"])
def test_an_actor_critic_is_not_loaded_onto_another_support(name: str, tmp_path: Path) -> None:
    make, steps = MODELS[name]
    model = make().learn(steps)
    model.save(tmp_path / "m.zip")
    with pytest.raises(RuntimeError, match=REFUSED):
        type(model).load(tmp_path / "m.zip", custom_objects={"v_min": -20.0})


def test_set_parameters_refuses_another_supports_networks() -> None:
    source, target = dqn("c51"), dqn("hl_gauss")
    with pytest.raises(RuntimeError, match=REFUSED):
        target.set_parameters(source.get_parameters())
    target.set_parameters(dqn("hl_gauss", seed=1).get_parameters())  # the same support loads


@pytest.mark.parametrize("name", list(MODELS))
def test_a_saved_policy_loads_on_its_support(name: str, tmp_path: Path) -> None:
    make, _ = MODELS[name]
    policy = make().policy
    policy.save(tmp_path / "policy.pth")
    loaded = type(policy).load(tmp_path / "policy.pth")
    obs = th.as_tensor(np.stack([policy.observation_space.sample() for _ in range(8)]))
    np.testing.assert_array_equal(
        loaded.predict(obs.numpy(), deterministic=True)[0],
        policy.predict(obs.numpy(), deterministic=True)[0],
    )
    for key, value in policy.state_dict().items():
        assert th.equal(loaded.state_dict()[key], value), key
