"""Helpers shared by the SB3 tests: a Dict-observation environment and a logger that collects."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.logger import KVWriter, Logger


class DictEnv(gym.Env):
    """A tiny Dict-observation env: reward 1 when the action matches the sign of ``vec[0]``."""

    def __init__(self, continuous: bool = False) -> None:
        self.observation_space = spaces.Dict(
            {
                "vec": spaces.Box(-1.0, 1.0, (3,), np.float32),
                "mode": spaces.Discrete(3),
            }
        )
        self.action_space = (
            spaces.Box(-1.0, 1.0, (1,), np.float32) if continuous else spaces.Discrete(2)
        )
        self._t = 0
        self._obs: dict[str, Any] = {}

    def _new_obs(self) -> dict[str, Any]:
        self._obs = {
            "vec": self.np_random.uniform(-1, 1, 3).astype(np.float32),
            "mode": int(self.np_random.integers(3)),
        }
        return self._obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        self._t = 0
        return self._new_obs(), {}

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        self._t += 1
        a = float(np.asarray(action).reshape(-1)[0])
        reward = float((a > 0.5) == (self._obs["vec"][0] > 0))
        return self._new_obs(), reward, False, self._t >= 20, {}


class KeyCollector(KVWriter):
    """Logger output that remembers every key and its last value."""

    def __init__(self) -> None:
        self.values: dict[str, Any] = {}

    def write(
        self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0
    ) -> None:
        self.values.update(key_values)


def collecting_logger() -> tuple[Logger, KeyCollector]:
    collector = KeyCollector()
    return Logger(folder=None, output_formats=[collector]), collector
