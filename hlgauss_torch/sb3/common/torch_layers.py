"""Features extractors (mirrors ``stable_baselines3.common.torch_layers``).

References:
    Young & Tian 2019, "MinAtar: An Atari-Inspired Testbed for Thorough and Reproducible
    Reinforcement Learning Experiments", arXiv 1903.03176.
"""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, NatureCNN
from torch import nn

__all__ = ["MinAtarCNN", "default_cnn_extractor"]

# NatureCNN's 8x8/4, 4x4/2, 3x3/1 convolutions need at least 36x36 pixels.
_NATURE_CNN_MIN_SIZE = 36


def _infer_channels_last(observation_space: spaces.Box) -> bool:
    """Channels-last unless the first dimension is the smallest.

    Ties (e.g. MinAtar Seaquest's ``(10, 10, 10)``) count as channels-last for non-uint8
    spaces, MinAtar's layout (SB3 only transposes uint8 images); uint8 ties follow SB3's
    heuristic (channels-first, what ``VecTransposeImage`` produces).
    """
    shape = observation_space.shape
    if shape[0] < shape[-1]:
        return False
    if shape[-1] < shape[0]:
        return True
    return observation_space.dtype != np.uint8


class MinAtarCNN(BaseFeaturesExtractor):
    """Small CNN for small images, e.g. MinAtar's ``Box(bool, (10, 10, C))`` observations.

    The network of the MinAtar DQN baseline (Young & Tian 2019): one 3x3 convolution with
    stride 1 (16 channels by default), ReLU, then a fully connected layer of ``features_dim``
    units with ReLU. It accepts channels-last ``(H, W, C)`` observations (MinAtar's layout,
    which SB3 does not transpose because the space is not uint8) and channels-first
    ``(C, H, W)`` ones (SB3's ``VecTransposeImage`` output), so it needs no wrapper. Any
    ``Box`` with 3 dimensions and ``H, W >= 3`` works; SB3's ``NatureCNN`` needs uint8 images
    of at least 36x36.

    Args:
        observation_space: A 3-D ``Box``.
        features_dim: Output size (default 128, the MinAtar baseline).
        n_channels: Convolution channels (default 16).
        channels_last: Layout of the observations; ``None`` (default) infers it: the smallest
            of the first and last dimensions is the channel axis, ties count as channels-last
            unless the space is uint8.

    Examples:
        >>> import numpy as np, torch
        >>> from gymnasium import spaces
        >>> cnn = MinAtarCNN(spaces.Box(0, 1, (10, 10, 4), dtype=bool))
        >>> cnn(torch.zeros(2, 10, 10, 4)).shape
        torch.Size([2, 128])
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        features_dim: int = 128,
        n_channels: int = 16,
        channels_last: bool | None = None,
    ) -> None:
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
            raise ValueError(
                f"MinAtarCNN needs a 3-D Box observation space (an image), got {observation_space}"
            )
        super().__init__(observation_space, features_dim)
        if channels_last is None:
            channels_last = _infer_channels_last(observation_space)
        self.channels_last = channels_last
        shape = observation_space.shape
        c, h, w = (shape[2], shape[0], shape[1]) if channels_last else shape
        if h < 3 or w < 3:
            raise ValueError(f"MinAtarCNN needs images of at least 3x3, got shape {shape}")
        self.cnn = nn.Sequential(
            nn.Conv2d(c, n_channels, kernel_size=3, stride=1), nn.ReLU(), nn.Flatten()
        )
        self.linear = nn.Sequential(
            nn.Linear(n_channels * (h - 2) * (w - 2), features_dim), nn.ReLU()
        )

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """Features ``(B, features_dim)`` of observations ``(B, H, W, C)`` or ``(B, C, H, W)``."""
        x = observations.permute(0, 3, 1, 2) if self.channels_last else observations
        return self.linear(self.cnn(x))


def default_cnn_extractor(
    observation_space: spaces.Space, normalize_images: bool = True
) -> type[BaseFeaturesExtractor]:
    """The features extractor ``CnnPolicy`` uses when none is given.

    :class:`MinAtarCNN` for 3-D ``Box`` observations smaller than 36x36 (e.g. MinAtar's
    boolean 10x10 grids), which SB3's ``NatureCNN`` cannot take whatever their dtype; SB3's
    ``NatureCNN`` for everything else, with SB3's checks kept: a 36x36 or larger observation
    that is not a uint8 image in ``[0, 255]`` is refused with SB3's ``AssertionError`` unless
    ``normalize_images=False`` (dividing a float image, e.g. one from ``VecNormalize``, by 255
    is a mistake SB3 refuses). This is what makes
    ``HLGaussDQN("CnnPolicy", "MinAtar/Breakout-v1")`` work without further arguments.

    Examples:
        >>> import numpy as np
        >>> from gymnasium import spaces
        >>> default_cnn_extractor(spaces.Box(0, 1, (10, 10, 4), dtype=bool)).__name__
        'MinAtarCNN'
        >>> default_cnn_extractor(spaces.Box(0, 255, (4, 84, 84), dtype=np.uint8)).__name__
        'NatureCNN'
        >>> float_image = spaces.Box(-10.0, 10.0, (1, 36, 36))  # NatureCNN refuses it ...
        >>> default_cnn_extractor(float_image).__name__
        'NatureCNN'
        >>> default_cnn_extractor(float_image, normalize_images=False).__name__  # ... not this
        'NatureCNN'
    """
    if isinstance(observation_space, spaces.Box) and len(observation_space.shape) == 3:
        shape = observation_space.shape
        hw = shape[:2] if _infer_channels_last(observation_space) else shape[1:]
        if min(hw) < _NATURE_CNN_MIN_SIZE:
            return MinAtarCNN
    return NatureCNN
