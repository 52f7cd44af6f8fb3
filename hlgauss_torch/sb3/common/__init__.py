"""Pieces shared by :mod:`hlgauss_torch.sb3`'s DQN, PPO and SAC.

The support and the loss an algorithm builds on it (:mod:`.support`), the out-of-support
warning and its record (:mod:`.out_of_support`), features extractors (:mod:`.torch_layers`),
MinAtar registration (:mod:`.minatar`) and the DQN recipes (:mod:`.hyperparams`).
"""

from .hyperparams import cartpole_dqn_kwargs, minatar_dqn_kwargs
from .minatar import maybe_register_minatar, register_minatar_envs
from .out_of_support import OutOfSupportMonitor, OutOfSupportWarning, suggest_support
from .support import LOSSES
from .torch_layers import MinAtarCNN, default_cnn_extractor

__all__ = [
    "LOSSES",
    "MinAtarCNN",
    "OutOfSupportMonitor",
    "OutOfSupportWarning",
    "cartpole_dqn_kwargs",
    "default_cnn_extractor",
    "maybe_register_minatar",
    "minatar_dqn_kwargs",
    "register_minatar_envs",
    "suggest_support",
]
