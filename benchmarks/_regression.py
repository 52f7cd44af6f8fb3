"""A small supervised regression task shared by the noisy-target and ablation experiments.

``make_friedman1`` (scikit-learn, generated: nothing to download): 10 features, 5 of them
informative, ``y = 10 sin(pi x1 x2) + 20 (x3 - 0.5)^2 + 10 x4 + 5 x5`` in about [0, 30]. An MLP
(10 -> 128 -> 128 -> head) is trained with Adam on noisy labels and evaluated on clean held-out
targets.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hlgauss_torch import C51Loss, HLGaussLoss, TwoHotLoss

N_TRAIN, N_TEST = 2000, 2000


def dataset(seed: int) -> tuple[torch.Tensor, ...]:
    from sklearn.datasets import make_friedman1

    x, y = make_friedman1(N_TRAIN + N_TEST, noise=0.0, random_state=seed)
    x, y = torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
    return x[:N_TRAIN], y[:N_TRAIN], x[N_TRAIN:], y[N_TRAIN:]


def support(y_train: torch.Tensor) -> tuple[float, float]:
    """Clean-target range with a 25 % margin on each side (the same for every method)."""
    lo, hi = float(y_train.min()), float(y_train.max())
    pad = 0.25 * (hi - lo)
    return lo - pad, hi + pad


def fit(
    method: str,
    x: torch.Tensor,
    y_noisy: torch.Tensor,
    x_test: torch.Tensor,
    y_test: torch.Tensor,
    *,
    seed: int,
    epochs: int,
    v_range: tuple[float, float],
    num_bins: int = 51,
    sigma_ratio: float = 0.75,
) -> dict[str, Any]:
    """Trains one model; ``method`` in mse, hl_gauss, two_hot, mse_categorical."""
    torch.manual_seed(seed)
    out = 1 if method == "mse" else num_bins
    model = nn.Sequential(
        nn.Linear(x.shape[1], 128), nn.ReLU(), nn.Linear(128, 128), nn.ReLU(), nn.Linear(128, out)
    )
    loss_fn: HLGaussLoss | TwoHotLoss | C51Loss | None
    if method == "hl_gauss":
        loss_fn = HLGaussLoss(*v_range, num_bins, sigma_ratio=sigma_ratio)
    elif method == "two_hot":
        loss_fn = TwoHotLoss(*v_range, num_bins)
    elif method == "mse_categorical":  # MSE on the expected value of a softmax head (§5.1.1)
        loss_fn = C51Loss(*v_range, num_bins)
    else:
        loss_fn = None
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def predict(inp: torch.Tensor) -> torch.Tensor:
        o = model(inp)
        return o.squeeze(-1) if loss_fn is None else loss_fn.value_from_logits(o)

    for _ in range(epochs):
        for idx in torch.randperm(len(x)).split(64):
            o = model(x[idx])
            if method == "mse":
                loss = F.mse_loss(o.squeeze(-1), y_noisy[idx])
            elif method == "mse_categorical":
                assert loss_fn is not None
                loss = F.mse_loss(loss_fn.value_from_logits(o), y_noisy[idx])
            else:
                assert loss_fn is not None
                loss = loss_fn(o, y_noisy[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    with torch.no_grad():
        rmse = torch.sqrt(F.mse_loss(predict(x_test), y_test)).item()
    return {"method": method, "seed": seed, "test_rmse": rmse}


def mean_sem(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1) / np.sqrt(a.size)) if a.size > 1 else 0.0
