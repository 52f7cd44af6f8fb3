"""Hyper-parameters to start from, shared by the demo, the examples and the benchmarks.

Each function returns a fresh ``dict`` of keyword arguments for :class:`HLGaussDQN` (or SB3's
``DQN``); the support arguments (``v_min``, ``v_max``, ``num_bins``) are left to the caller.
"""

from __future__ import annotations

from typing import Any

__all__ = ["cartpole_dqn_kwargs", "minatar_dqn_kwargs"]


def cartpole_dqn_kwargs() -> dict[str, Any]:
    """rl-zoo3's tuned DQN hyper-parameters for CartPole-v1 (``hyperparams/dqn.yml``).

    Returns 128 gradient steps every 256 environment steps, Adam at 2.3e-3, a ``[256, 256]``
    MLP; rl-zoo3 trains for 50k steps. Pair with ``v_min=0, v_max=100`` (rewards of 1,
    ``gamma=0.99``).

    Examples:
        >>> from hlgauss_torch.sb3 import HLGaussDQN
        >>> kwargs = cartpole_dqn_kwargs()
        >>> kwargs["train_freq"], kwargs["gradient_steps"]
        (256, 128)
        >>> model = HLGaussDQN("MlpPolicy", "CartPole-v1", v_min=0.0, v_max=100.0, **kwargs)
    """
    return dict(
        learning_rate=2.3e-3,
        batch_size=64,
        buffer_size=100_000,
        learning_starts=1000,
        gamma=0.99,
        target_update_interval=10,
        train_freq=256,
        gradient_steps=128,
        exploration_fraction=0.16,
        exploration_final_eps=0.04,
        policy_kwargs=dict(net_arch=[256, 256]),
    )


def minatar_dqn_kwargs() -> dict[str, Any]:
    """DQN settings for MinAtar with the paper's Appendix B values where they apply.

    Adam at 2.5e-4, batch 32, one update every 4 environment steps, a target network synced
    every 1000 steps, epsilon annealed to 0.01 over the first 20 % of training, and SB3's
    default ``gamma=0.99``; use with ``"CnnPolicy"`` (which picks ``MinAtarCNN``) and the
    paper's ``[-10, 10]`` support.

    Examples:
        >>> minatar_dqn_kwargs()["train_freq"]
        4
    """
    return dict(
        learning_rate=2.5e-4,
        batch_size=32,
        buffer_size=100_000,
        learning_starts=5000,
        gamma=0.99,
        target_update_interval=1000,
        train_freq=4,
        gradient_steps=1,
        exploration_fraction=0.2,
        exploration_final_eps=0.01,
    )
