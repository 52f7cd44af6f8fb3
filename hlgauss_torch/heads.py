"""A categorical value head: features -> logits over bins, with a readout."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from . import functional as F
from .support import _SupportModule

__all__ = ["CategoricalHead"]


class CategoricalHead(_SupportModule):
    """Linear layer producing ``(*batch, n_outputs, K)`` logits, plus value and probabilities.

    Replaces the ``nn.Linear(in_features, n_outputs)`` that ends a regression or Q-network:
    each of the ``n_outputs`` values (e.g. one per action) gets ``K`` logits over the
    support's bin centres (HL-Gauss) or atoms (Two-Hot, C51).

    Args:
        in_features: Size of the input features.
        centers: ``(K,)`` values the bins stand for, e.g. ``loss.centers``.
        n_outputs: Number of values predicted per input; ``None`` (default) drops that
            dimension, giving ``(*batch, K)`` logits.
        bias: Whether the linear layer has a bias.

    Examples:
        >>> import torch
        >>> from hlgauss_torch import HLGaussLoss
        >>> loss_fn = HLGaussLoss(-10.0, 10.0, 51)
        >>> head = CategoricalHead.for_loss(64, loss_fn, n_outputs=4)
        >>> x = torch.randn(8, 64)
        >>> head(x).shape, head.value(x).shape
        (torch.Size([8, 4, 51]), torch.Size([8, 4]))
    """

    centers: Tensor
    _support_buffers = ("centers",)

    def __init__(
        self,
        in_features: int,
        centers: Tensor | Sequence[float],
        n_outputs: int | None = None,
        bias: bool = True,
    ) -> None:
        super().__init__()
        c = torch.as_tensor(centers, dtype=torch.float32).detach().clone()
        if c.ndim != 1 or c.numel() < 2:
            raise ValueError(f"centers must be 1-D with at least 2 entries, got {tuple(c.shape)}")
        if n_outputs is not None and n_outputs < 1:
            raise ValueError(f"n_outputs must be >= 1 or None, got {n_outputs}")
        self.n_outputs = n_outputs
        self.num_bins = int(c.numel())
        self.linear = nn.Linear(in_features, (n_outputs or 1) * self.num_bins, bias=bias)
        self.register_buffer("centers", c)

    @classmethod
    def for_loss(
        cls, in_features: int, loss: nn.Module, n_outputs: int | None = None, bias: bool = True
    ) -> CategoricalHead:
        """A head on the support of ``loss`` (any loss of this package)."""
        centers = getattr(loss, "centers", None)
        if not isinstance(centers, Tensor):
            raise TypeError(f"{type(loss).__name__} has no 'centers' buffer")
        return cls(in_features, centers, n_outputs=n_outputs, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        """Logits ``(*batch, n_outputs, K)`` (or ``(*batch, K)`` if ``n_outputs`` is None)."""
        out = self.linear(x)
        if self.n_outputs is None:
            return out
        return out.unflatten(-1, (self.n_outputs, self.num_bins))

    def probs(self, x: Tensor) -> Tensor:
        """Softmax probabilities over the bins, same shape as :meth:`forward`."""
        return torch.softmax(self(x).float(), dim=-1)

    def value(self, x: Tensor) -> Tensor:
        """Expected value over the bins: ``(*batch, n_outputs)`` (or ``(*batch)``)."""
        return F.expected_value(self(x), self.centers)

    def extra_repr(self) -> str:
        """The constructor arguments shown by ``repr``."""
        return f"n_outputs={self.n_outputs}, num_bins={self.num_bins}"
