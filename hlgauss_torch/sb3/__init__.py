"""Stable-Baselines3 integration: ``HLGaussDQN``, ``HLGaussPPO``, ``HLGaussSAC``, policies.

Laid out as SB3 is: :mod:`.dqn`, :mod:`.ppo` and :mod:`.sac` each hold an algorithm and its
policies, :mod:`.common` what they share.

Needs the optional extra: ``pip install "hlgauss-torch[sb3]"`` (stable-baselines3 and
gymnasium). See Farebrother et al. 2024, arXiv 2403.03950.

Examples:
    >>> from hlgauss_torch.sb3 import HLGaussDQN
    >>> model = HLGaussDQN("MlpPolicy", "CartPole-v1", v_min=0.0, v_max=100.0, num_bins=51)
"""

try:
    import gymnasium  # noqa: F401
    import stable_baselines3  # noqa: F401
except ImportError as e:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError(
        "hlgauss_torch.sb3 needs stable-baselines3 and gymnasium, which are not installed "
        f'({e}). Install them with: pip install "hlgauss-torch[sb3]"'
    ) from e

from .common import (
    LOSSES,
    MinAtarCNN,
    OutOfSupportWarning,
    cartpole_dqn_kwargs,
    default_cnn_extractor,
    minatar_dqn_kwargs,
    register_minatar_envs,
)
from .dqn import (
    CategoricalCnnPolicy,
    CategoricalDQNPolicy,
    CategoricalMultiInputPolicy,
    CategoricalQNetwork,
    HLGaussDQN,
)
from .ppo import (
    CategoricalActorCriticCnnPolicy,
    CategoricalActorCriticPolicy,
    CategoricalMultiInputActorCriticPolicy,
    HLGaussPPO,
)
from .sac import (
    CategoricalContinuousCritic,
    CategoricalSACCnnPolicy,
    CategoricalSACMultiInputPolicy,
    CategoricalSACPolicy,
    HLGaussSAC,
)

__all__ = [
    "LOSSES",
    "CategoricalActorCriticCnnPolicy",
    "CategoricalActorCriticPolicy",
    "CategoricalCnnPolicy",
    "CategoricalContinuousCritic",
    "CategoricalDQNPolicy",
    "CategoricalMultiInputActorCriticPolicy",
    "CategoricalMultiInputPolicy",
    "CategoricalQNetwork",
    "CategoricalSACCnnPolicy",
    "CategoricalSACMultiInputPolicy",
    "CategoricalSACPolicy",
    "HLGaussDQN",
    "HLGaussPPO",
    "HLGaussSAC",
    "MinAtarCNN",
    "OutOfSupportWarning",
    "cartpole_dqn_kwargs",
    "default_cnn_extractor",
    "minatar_dqn_kwargs",
    "register_minatar_envs",
]
