"""``HLGaussPPO`` and its policies (mirrors ``stable_baselines3.ppo``)."""

from .policies import (
    CategoricalActorCriticCnnPolicy,
    CategoricalActorCriticPolicy,
    CategoricalMultiInputActorCriticPolicy,
)
from .ppo import HLGaussPPO

__all__ = [
    "CategoricalActorCriticCnnPolicy",
    "CategoricalActorCriticPolicy",
    "CategoricalMultiInputActorCriticPolicy",
    "HLGaussPPO",
]
