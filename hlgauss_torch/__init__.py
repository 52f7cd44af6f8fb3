"""hlgauss-torch: train value functions and regression heads by classification.

Implements the target constructions of Farebrother et al. 2024, "Stop Regressing: Training
Value Functions via Classification for Scalable Deep RL" (arXiv 2403.03950): HL-Gauss,
Two-Hot and the C51 categorical projection, with a fused cross-entropy. Importing this package
needs only torch and numpy; the Stable-Baselines3 integration is :mod:`hlgauss_torch.sb3`.
"""

from . import functional, support, transforms
from .growth import grow_support
from .heads import CategoricalHead, init_categorical_bias_
from .losses import C51Loss, CategoricalProjection, HLGaussLoss, TwoHotLoss
from .support import Support, padded_range, return_range, transformed_edges
from .transforms import HTransform, SymlogTransform, h_inverse, h_transform, symexp, symlog

__version__ = "0.1.0"

__all__ = [
    "C51Loss",
    "CategoricalHead",
    "CategoricalProjection",
    "HLGaussLoss",
    "HTransform",
    "Support",
    "SymlogTransform",
    "TwoHotLoss",
    "__version__",
    "functional",
    "grow_support",
    "h_inverse",
    "h_transform",
    "init_categorical_bias_",
    "padded_range",
    "return_range",
    "support",
    "symexp",
    "symlog",
    "transformed_edges",
    "transforms",
]
