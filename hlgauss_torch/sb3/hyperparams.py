"""The recipes under their former module path.

They live in :mod:`hlgauss_torch.sb3.common.hyperparams`; import them from
:mod:`hlgauss_torch.sb3`.
"""

from .common.hyperparams import RECOMMENDED_LOSS, cartpole_dqn_kwargs, minatar_dqn_kwargs

__all__ = ["RECOMMENDED_LOSS", "cartpole_dqn_kwargs", "minatar_dqn_kwargs"]
