"""``HLGaussDQN`` and its policies (mirrors ``stable_baselines3.dqn``)."""

from .dqn import HLGaussDQN
from .policies import (
    LOSSES,
    SCALAR_LOSSES,
    CategoricalCnnPolicy,
    CategoricalDQNPolicy,
    CategoricalMultiInputPolicy,
    CategoricalQNetwork,
    DQNLoss,
    ScalarQNetwork,
    q_network_class,
)

__all__ = [
    "LOSSES",
    "SCALAR_LOSSES",
    "CategoricalCnnPolicy",
    "CategoricalDQNPolicy",
    "CategoricalMultiInputPolicy",
    "CategoricalQNetwork",
    "DQNLoss",
    "HLGaussDQN",
    "ScalarQNetwork",
    "q_network_class",
]
