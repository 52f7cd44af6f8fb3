"""Optimizer helpers: a leaner ``clip_grad_norm_`` and PyTorch's fused Adam where it applies."""

from __future__ import annotations

import functools
from collections.abc import Iterable
from typing import Any

import torch as th

__all__ = ["clip_grad_norm", "with_fused_adam"]


#: devices whose gradients :func:`clip_grad_norm` clips with its own few ops
_LEAN_CLIP_DEVICES = ("cpu", "cuda")


def clip_grad_norm(parameters: Iterable[th.Tensor], max_norm: float) -> None:
    """``torch.nn.utils.clip_grad_norm_(parameters, max_norm)``, bit for bit, in fewer steps.

    The gradients are scaled in place by ``min(max_norm / (||g||_2 + 1e-6), 1)``, with the
    2-norm taken over all of them, with the very operations PyTorch's function runs for
    gradients that share one CPU or CUDA device and one dtype (per-tensor norms by
    ``_foreach_norm``, their norm, ``_foreach_mul_``). PyTorch's function adds Python around
    them (grouping the tensors by device and dtype, two ``no_grad`` blocks): about 0.05 ms of
    a 2.5 ms CartPole DQN step on CPU, a third of its clipping time. Other cases (mixed
    devices or dtypes, other devices, tensor subclasses) call PyTorch's function. No host
    sync.

    Args:
        parameters: The parameters whose ``.grad`` to clip; those without one are skipped.
        max_norm: The largest total 2-norm kept (> 0).

    Examples:
        >>> import torch
        >>> from hlgauss_torch.sb3 import clip_grad_norm
        >>> p = torch.nn.Parameter(torch.zeros(2))
        >>> p.grad = torch.tensor([3.0, 4.0])  # norm 5
        >>> clip_grad_norm([p], 1.0)
        >>> p.grad
        tensor([0.6000, 0.8000])
    """
    params = list(parameters)
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    first = grads[0]
    if first.device.type not in _LEAN_CLIP_DEVICES or not all(
        type(g) is th.Tensor and g.device == first.device and g.dtype == first.dtype for g in grads
    ):
        th.nn.utils.clip_grad_norm_(params, max_norm)
        return
    with th.no_grad():
        total = th.linalg.vector_norm(th.stack(th._foreach_norm(grads, 2.0)), 2.0)
        # PyTorch computes max_norm / (total + 1e-6) as Tensor.__rdiv__: reciprocal, then mul
        coef = th.clamp((total + 1e-6).reciprocal() * float(max_norm), max=1.0)
        th._foreach_mul_(grads, coef)


#: optimizer_kwargs that choose Adam's implementation or need the for-loop one
_IMPLEMENTATION_KWARGS = ("fused", "foreach", "differentiable")


@functools.cache
def _fused_adam_supported(device_type: str) -> bool:
    """Whether this PyTorch runs ``Adam(fused=True)`` steps on ``device_type`` (CPU: 2.4+)."""
    try:
        p = th.zeros(1, device=device_type, requires_grad=True)
        p.grad = th.zeros_like(p)
        th.optim.Adam([p], fused=True).step()
    except (RuntimeError, ValueError, TypeError, AssertionError):
        return False
    return True


def with_fused_adam(
    policy_kwargs: dict[str, Any],
    device: th.device,
    adam_defaults: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """``policy_kwargs`` with ``optimizer_kwargs["fused"] = True`` where that is the only change.

    SB3's policies default to ``torch.optim.Adam`` in its for-loop implementation on CPU, which
    launches about ten small operations per parameter tensor per step (0.55 ms of a 2.5 ms
    CartPole DQN step). PyTorch's fused implementation does the same update (up to float
    rounding) in one kernel per step. It is chosen when the optimizer is ``Adam`` or ``AdamW``
    (the default), the user's ``optimizer_kwargs`` choose no implementation (``fused``,
    ``foreach``) and need no differentiable step, and this PyTorch runs fused steps both on
    the CPU (where SB3 builds the policy) and on ``device``; otherwise ``policy_kwargs`` is
    returned unchanged. A copy is returned; the input is not modified. ``HLGaussDQN``,
    ``HLGaussPPO`` and ``HLGaussSAC`` apply it to their ``policy_kwargs``.

    Args:
        policy_kwargs: The model's ``policy_kwargs``.
        device: The model's device.
        adam_defaults: The ``optimizer_kwargs`` the policy gives ``Adam`` when it is given
            none, kept: SB3's ``ActorCriticPolicy`` (PPO, A2C) uses ``{"eps": 1e-5}``, which
            passing any ``optimizer_kwargs`` would otherwise drop.

    Examples:
        >>> import torch
        >>> from hlgauss_torch.sb3 import with_fused_adam
        >>> with_fused_adam({"net_arch": [64]}, torch.device("cpu"))["optimizer_kwargs"]
        {'fused': True}
        >>> with_fused_adam({}, torch.device("cpu"), adam_defaults={"eps": 1e-5})
        {'optimizer_kwargs': {'fused': True, 'eps': 1e-05}}
        >>> with_fused_adam({"optimizer_kwargs": {"fused": False}}, torch.device("cpu"))
        {'optimizer_kwargs': {'fused': False}}
    """
    kwargs = dict(policy_kwargs)
    optimizer_class = kwargs.get("optimizer_class", th.optim.Adam)
    given = kwargs.get("optimizer_kwargs")
    optimizer_kwargs = dict(given or {})
    if given is None and optimizer_class is th.optim.Adam:
        optimizer_kwargs = dict(adam_defaults or {})
    if (
        optimizer_class not in (th.optim.Adam, th.optim.AdamW)
        or any(key in optimizer_kwargs for key in _IMPLEMENTATION_KWARGS)
        or not _fused_adam_supported("cpu")
        or not _fused_adam_supported(th.device(device).type)
    ):
        return kwargs
    kwargs["optimizer_kwargs"] = {"fused": True, **optimizer_kwargs}
    return kwargs
