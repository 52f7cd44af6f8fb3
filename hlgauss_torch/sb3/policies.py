"""The DQN and PPO policies under the module path that models saved before the SB3 layout name.

SB3's ``save`` pickles the policy class by its import path, so this module keeps that path
loadable. Import the policies from :mod:`hlgauss_torch.sb3`; they live in
:mod:`hlgauss_torch.sb3.dqn.policies` and :mod:`hlgauss_torch.sb3.ppo.policies`.
"""

from .common.support import make_centers
from .common.torch_layers import MinAtarCNN, default_cnn_extractor
from .dqn.policies import (
    CategoricalCnnPolicy,
    CategoricalDQNPolicy,
    CategoricalMultiInputPolicy,
    CategoricalQNetwork,
    ScalarQNetwork,
)
from .ppo.policies import (
    CategoricalActorCriticCnnPolicy,
    CategoricalActorCriticPolicy,
    CategoricalMultiInputActorCriticPolicy,
    CategoricalValueHead,
)

__all__ = [
    "CategoricalActorCriticCnnPolicy",
    "CategoricalActorCriticPolicy",
    "CategoricalCnnPolicy",
    "CategoricalDQNPolicy",
    "CategoricalMultiInputActorCriticPolicy",
    "CategoricalMultiInputPolicy",
    "CategoricalQNetwork",
    "CategoricalValueHead",
    "MinAtarCNN",
    "ScalarQNetwork",
    "default_cnn_extractor",
    "make_centers",
]
