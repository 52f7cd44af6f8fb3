"""``HLGaussDQN`` and its policies (mirrors ``stable_baselines3.dqn``)."""

from .dqn import LOSSES, DQNLoss, HLGaussDQN
from .policies import (
    CategoricalCnnPolicy,
    CategoricalDQNPolicy,
    CategoricalMultiInputPolicy,
    CategoricalQNetwork,
)

__all__ = [
    "LOSSES",
    "CategoricalCnnPolicy",
    "CategoricalDQNPolicy",
    "CategoricalMultiInputPolicy",
    "CategoricalQNetwork",
    "DQNLoss",
    "HLGaussDQN",
]
