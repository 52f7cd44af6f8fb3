"""Research ablations of ``HLGaussDQN`` that the library does not ship.

``AblationDQN`` is ``HLGaussDQN`` plus ``loss="mse_categorical"``: the paper's §5.1.1
ablation, the categorical Q-network of ``"hl_gauss"`` (the same head, on the same bins)
trained by the squared error between its expected value and the TD target. It separates the
representation (a softmax over bins) from the loss (cross-entropy vs regression). The recipe
functions here accept it too: its recipe is MSE's (the same learning-rate sweep chose the same
rate for both), with the loss swapped.
"""

from __future__ import annotations

from typing import Any, Literal

import torch as th
from torch import nn
from torch.nn import functional as F

from hlgauss_torch.sb3 import HLGaussDQN
from hlgauss_torch.sb3 import cartpole_dqn_kwargs as _cartpole_dqn_kwargs
from hlgauss_torch.sb3 import minatar_dqn_kwargs as _minatar_dqn_kwargs
from hlgauss_torch.sb3.common.support import make_loss

__all__ = ["ABLATIONS", "AblationDQN", "DQNLoss", "cartpole_dqn_kwargs", "minatar_dqn_kwargs"]

DQNLoss = Literal["hl_gauss", "two_hot", "c51", "mse", "huber", "mse_categorical"]
#: the losses this module adds to the library's
ABLATIONS = ("mse_categorical",)


class AblationDQN(HLGaussDQN):
    """``HLGaussDQN`` that also trains ``loss="mse_categorical"``."""

    def _make_loss(self) -> nn.Module | None:
        if self.loss != "mse_categorical":
            return super()._make_loss()
        # the HL-Gauss loss of the same support: its centres are the network's bins
        return make_loss("hl_gauss", self.v_min, self.v_max, self.num_bins)

    def _loss(
        self,
        observations: Any,
        actions: th.Tensor,
        next_observations: Any,
        rewards: th.Tensor,
        dones: th.Tensor,
        discounts: th.Tensor | float,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        if self.loss != "mse_categorical":
            return super()._loss(
                observations, actions, next_observations, rewards, dones, discounts
            )
        with th.no_grad():
            next_q = self.q_net_target(next_observations)
            if self.double_q:
                next_actions = self.q_net(next_observations).argmax(dim=1, keepdim=True)
                next_value = next_q.gather(1, next_actions)
            else:
                next_value = next_q.max(dim=1, keepdim=True).values
            target_q = rewards + (1.0 - dones) * discounts * next_value  # (B, 1)
        logits = self.q_net.forward_logits(observations)  # (B, A, K)
        index = actions.long().unsqueeze(-1).expand(-1, 1, logits.shape[-1])
        current_logits = logits.gather(1, index).squeeze(1)  # (B, K)
        current_q = self.q_net.head.value_from_logits(logits).gather(1, actions.long())
        return F.mse_loss(current_q, target_q), target_q, current_logits.detach()


def _ablation_recipe(recipe: Any, loss: str | None, tuned: bool) -> dict[str, Any]:
    if loss not in ABLATIONS:
        return recipe(loss, tuned=tuned)
    return {**recipe("mse", tuned=tuned), "loss": loss}


def cartpole_dqn_kwargs(loss: str | None = None, *, tuned: bool = True) -> dict[str, Any]:
    """The library's CartPole recipe, for ``mse_categorical`` too (MSE's, loss swapped)."""
    return _ablation_recipe(_cartpole_dqn_kwargs, loss, tuned)


def minatar_dqn_kwargs(loss: str | None = None, *, tuned: bool = True) -> dict[str, Any]:
    """The library's MinAtar recipe, for ``mse_categorical`` too (MSE's, loss swapped)."""
    return _ablation_recipe(_minatar_dqn_kwargs, loss, tuned)
