"""``HLGaussSAC`` and its policies (mirrors ``stable_baselines3.sac``)."""

from .policies import (
    CategoricalContinuousCritic,
    CategoricalSACCnnPolicy,
    CategoricalSACMultiInputPolicy,
    CategoricalSACPolicy,
)
from .sac import HLGaussSAC

__all__ = [
    "CategoricalContinuousCritic",
    "CategoricalSACCnnPolicy",
    "CategoricalSACMultiInputPolicy",
    "CategoricalSACPolicy",
    "HLGaussSAC",
]
