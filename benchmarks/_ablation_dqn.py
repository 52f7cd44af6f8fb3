"""Research ablations of ``HLGaussDQN`` that the library does not ship.

``AblationDQN`` is ``HLGaussDQN`` plus ``loss="mse_categorical"``: the paper's §5.1.1
ablation, the categorical Q-network of ``"hl_gauss"`` (the same head, on the same bins)
trained by the squared error between its expected value and the TD target. It separates the
representation (a softmax over bins) from the loss (cross-entropy vs regression). The recipe
functions here accept it too: its recipe is MSE's (the same learning-rate sweep chose the same
rate for both), with the loss swapped. ``AblationDQN._loss`` also gives the scalar losses'
minibatch loss, which the diagnostics of ``benchmarks/rl_diagnose.py`` differentiate.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal, cast

import torch as th
from torch import nn
from torch.nn import functional as F

from hlgauss_torch.sb3 import HLGaussDQN
from hlgauss_torch.sb3 import cartpole_dqn_kwargs as _cartpole_dqn_kwargs
from hlgauss_torch.sb3 import minatar_dqn_kwargs as _minatar_dqn_kwargs
from hlgauss_torch.sb3.common.support import make_loss

if TYPE_CHECKING:
    from hlgauss_torch.sb3.dqn import DQNLoss as LibraryLoss

__all__ = ["ABLATIONS", "AblationDQN", "DQNLoss", "cartpole_dqn_kwargs", "minatar_dqn_kwargs"]

DQNLoss = Literal["hl_gauss", "two_hot", "c51", "mse", "huber", "mse_categorical"]
#: the losses this module adds to the library's
ABLATIONS = ("mse_categorical",)
#: the library's losses that train through SB3's DQN code
SCALAR_LOSSES = ("mse", "huber")


class AblationDQN(HLGaussDQN):
    """``HLGaussDQN`` that also trains ``loss="mse_categorical"``."""

    def __init__(self, *args: Any, loss: DQNLoss = "hl_gauss", **kwargs: Any) -> None:
        # HLGaussDQN validates the name where it builds the loss (_make_loss, overridden here)
        super().__init__(*args, loss=cast("LibraryLoss", loss), **kwargs)

    def _make_loss(self) -> nn.Module | None:
        if self.loss != "mse_categorical":
            return super()._make_loss()
        # the HL-Gauss loss of the same support: its centres are the network's bins
        return make_loss("hl_gauss", self.v_min, self.v_max, self.num_bins)

    def _loss(  # type: ignore[override]
        self,
        observations: Any,
        actions: th.Tensor,
        next_observations: Any,
        rewards: th.Tensor,
        dones: th.Tensor,
        discounts: th.Tensor | float,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """The minibatch loss, TD targets and taken actions' logits, for every loss.

        The scalar losses (which train through SB3's code) get SB3's TD loss here too, with
        ``None`` for the logits, so that the diagnostics (``benchmarks/rl_diagnose.py``) can
        take its gradient.
        """
        if self.loss in SCALAR_LOSSES:
            with th.no_grad():
                next_q = self.q_net_target(next_observations).max(dim=1, keepdim=True).values
                target_q = rewards + (1 - dones) * discounts * next_q
            current_q = th.gather(self.q_net(observations), dim=1, index=actions.long())
            loss_fn = F.smooth_l1_loss if self.loss == "huber" else F.mse_loss
            return loss_fn(current_q, target_q), target_q, None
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
