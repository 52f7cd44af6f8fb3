"""The optimizers of HLGaussPPO and HLGaussSAC are SB3's unless the user chooses others."""

from __future__ import annotations

from typing import Any

import pytest
import torch as th

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO, SAC

from hlgauss_torch.sb3 import HLGaussPPO, HLGaussSAC


def ppo(algorithm: type[Any], **policy_kwargs: Any) -> Any:
    kwargs: dict[str, Any] = dict(n_steps=64, batch_size=32, seed=0)
    if algorithm is HLGaussPPO:
        kwargs.update(v_min=0.0, v_max=100.0)
    return algorithm("MlpPolicy", "CartPole-v1", policy_kwargs=policy_kwargs, **kwargs)


def sac(algorithm: type[Any], **policy_kwargs: Any) -> Any:
    kwargs: dict[str, Any] = dict(buffer_size=100, learning_starts=10, batch_size=8, seed=0)
    if algorithm is HLGaussSAC:
        kwargs.update(v_min=-1700.0, v_max=0.0)
    return algorithm("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, **kwargs)


def optimizers(model: Any) -> list[th.optim.Optimizer]:
    if isinstance(model, SAC):
        return [model.actor.optimizer, model.critic.optimizer]
    return [model.policy.optimizer]


def same_step(ours: th.optim.Optimizer, sb3: th.optim.Optimizer) -> tuple[bool, bool]:
    """Steps copies of both on the same parameters and gradients: (bit-equal, close)."""
    gen = th.Generator().manual_seed(0)
    results = []
    for optimizer in (ours, sb3):
        params = [th.nn.Parameter(th.randn(5, 3, generator=gen)) for _ in range(3)]
        grads = [th.randn(5, 3, generator=gen) for _ in params]
        gen.manual_seed(0)
        copy = type(optimizer)(params, **optimizer.defaults)
        for _ in range(3):
            for p, g in zip(params, grads):
                p.grad = g.clone()
            copy.step()
        results.append(th.cat([p.detach().flatten() for p in params]))
    return bool(th.equal(*results)), bool(th.allclose(*results, rtol=1e-6, atol=1e-7))


@pytest.mark.parametrize("make", [ppo, sac], ids=["ppo", "sac"])
def test_the_default_optimizer_is_sb3s_bit_for_bit(make: Any) -> None:
    ours = make(HLGaussPPO if make is ppo else HLGaussSAC)
    sb3 = make(PPO if make is ppo else SAC)
    for mine, theirs in zip(optimizers(ours), optimizers(sb3), strict=True):
        assert type(mine) is type(theirs)
        assert mine.defaults == theirs.defaults  # PPO: SB3's eps=1e-5
        assert same_step(mine, theirs)[0]  # bit for bit
    if make is ppo:
        assert ours.policy.optimizer.defaults["eps"] == 1e-5


def test_user_optimizer_choices_are_kept() -> None:
    model = ppo(HLGaussPPO, optimizer_kwargs=dict(foreach=True))
    assert model.policy.optimizer.defaults["foreach"] is True
    assert model.policy.optimizer.defaults["eps"] == 1e-8  # SB3's rule: given kwargs, no 1e-5
    adamw = ppo(HLGaussPPO, optimizer_class=th.optim.AdamW)
    assert isinstance(adamw.policy.optimizer, th.optim.AdamW)
    fused = sac(HLGaussSAC, optimizer_kwargs=dict(fused=True))
    assert all(o.defaults["fused"] is True for o in optimizers(fused))


def test_a_chosen_optimizer_survives_save_and_load(tmp_path: Any) -> None:
    model = sac(HLGaussSAC, optimizer_kwargs=dict(fused=True))
    model.learn(20)
    model.save(tmp_path / "sac")
    loaded = HLGaussSAC.load(tmp_path / "sac", env=model.get_env())
    assert loaded.critic.optimizer.defaults["fused"] is True
    loaded.learn(12)
