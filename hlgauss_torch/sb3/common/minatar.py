"""MinAtar's gymnasium environments, registered on demand."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

__all__ = ["maybe_register_minatar", "register_minatar_envs"]


def register_minatar_envs() -> bool:
    """Registers MinAtar's gymnasium environments (``"MinAtar/Breakout-v1"``, ...) if needed.

    ``import minatar`` does not register them; this calls ``minatar.gym.register_envs()``
    once. ``HLGaussDQN`` and ``HLGaussPPO`` call it when given an environment id starting
    with ``"MinAtar/"``, so ``HLGaussDQN("CnnPolicy", "MinAtar/Breakout-v1")`` works as is.

    Returns:
        Whether the environments are registered (``False`` if ``minatar`` is not installed).

    Examples:
        >>> import gymnasium as gym
        >>> from hlgauss_torch.sb3 import register_minatar_envs
        >>> registered = register_minatar_envs()  # False, and a no-op, without minatar
        >>> registered == ("MinAtar/Breakout-v1" in gym.registry)
        True
        >>> if registered:
        ...     env = gym.make("MinAtar/Breakout-v1")
        ...     assert env.observation_space.shape == (10, 10, 4)  # channels-last bool grid
    """
    if "MinAtar/Breakout-v1" in gym.registry:
        return True
    try:
        from minatar.gym import register_envs
    except ImportError:
        return False
    register_envs()
    return True


def maybe_register_minatar(env: Any) -> None:
    """Registers MinAtar's environments when ``env`` is a ``"MinAtar/..."`` id."""
    if isinstance(env, str) and env.startswith("MinAtar/"):
        register_minatar_envs()
