"""NumPy scalars (as read from yml files, sweeps or arrays) are numbers to the SB3 agents."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from hlgauss_torch.sb3 import HLGaussDQN, HLGaussPPO, HLGaussSAC
from hlgauss_torch.sb3.common.support import make_loss

NUMPY_SUPPORT = {"num_bins": np.int64(11), "v_min": np.float32(0), "v_max": np.float32(100)}


def test_the_loss_accepts_numpy_scalars_and_refuses_other_types() -> None:
    loss = make_loss(
        "hl_gauss", sigma=np.float32(2.0), sigma_ratio=np.float64(0.75), **NUMPY_SUPPORT
    )
    assert loss is not None and loss.num_bins == 11 and loss.sigma == 2.0
    for bad in (True, "1.0"):
        with pytest.raises(TypeError, match="sigma must be a real number"):
            make_loss("hl_gauss", 0.0, 1.0, 11, sigma=bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="num_bins must be an integer"):
        make_loss("hl_gauss", 0.0, 1.0, np.float64(11))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("cls", "env", "extra"),
    [
        (HLGaussDQN, "CartPole-v1", {"learning_starts": 0}),
        (HLGaussPPO, "CartPole-v1", {"n_steps": 32, "batch_size": 32}),
        (HLGaussSAC, "Pendulum-v1", {"learning_starts": 0}),
    ],
)
def test_agents_built_with_numpy_scalars_train(cls: Any, env: str, extra: dict[str, Any]) -> None:
    model = cls("MlpPolicy", env, sigma_ratio=np.float32(0.75), seed=0, **NUMPY_SUPPORT, **extra)
    model.learn(32)
