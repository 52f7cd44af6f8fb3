"""Pieces shared by :mod:`hlgauss_torch.sb3`'s DQN, PPO and SAC.

Support resolution and argument checks (:mod:`.support`), the out-of-support warning
(:mod:`.out_of_support`), optimizer helpers (:mod:`.optim`), features extractors
(:mod:`.torch_layers`), MinAtar registration (:mod:`.minatar`) and the recipes
(:mod:`.hyperparams`).
"""

from .hyperparams import cartpole_dqn_kwargs, minatar_dqn_kwargs
from .minatar import maybe_register_minatar, register_minatar_envs
from .optim import clip_grad_norm, with_fused_adam
from .out_of_support import (
    OUT_OF_SUPPORT_WARN_FRACTION,
    OutOfSupportMonitor,
    OutOfSupportWarning,
    ReportsOutOfSupport,
    suggest_support,
    target_range_stats,
)
from .support import (
    DEFAULT_NUM_BINS,
    DEFAULT_SIGMA_RATIO,
    DEFAULT_V_MAX,
    DEFAULT_V_MIN,
    Layout,
    check_algorithm_args,
    check_centers,
    check_policy,
    check_sigma,
    check_support_args,
    make_centers,
    resolve_support,
)
from .torch_layers import MinAtarCNN, default_cnn_extractor

__all__ = [
    "DEFAULT_NUM_BINS",
    "DEFAULT_SIGMA_RATIO",
    "DEFAULT_V_MAX",
    "DEFAULT_V_MIN",
    "OUT_OF_SUPPORT_WARN_FRACTION",
    "Layout",
    "MinAtarCNN",
    "OutOfSupportMonitor",
    "OutOfSupportWarning",
    "ReportsOutOfSupport",
    "cartpole_dqn_kwargs",
    "check_algorithm_args",
    "check_centers",
    "check_policy",
    "check_sigma",
    "check_support_args",
    "clip_grad_norm",
    "default_cnn_extractor",
    "make_centers",
    "maybe_register_minatar",
    "minatar_dqn_kwargs",
    "register_minatar_envs",
    "resolve_support",
    "suggest_support",
    "target_range_stats",
    "with_fused_adam",
]
