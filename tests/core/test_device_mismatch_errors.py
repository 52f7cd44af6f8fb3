"""Inputs on another device than a module's support buffers: a clear error naming the fix.

No CUDA here: the ``meta`` device stands in for "another device". Before the check, CPU inputs
with buffers elsewhere reached the CPU kernels, which read the other device's memory as host
memory (a crash, or garbage on a real GPU); the PyTorch path raised PyTorch's own error from
deep inside the maths, without the fix.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import pytest
import torch
from _helpers import backend_independent
from torch import Tensor, nn

from hlgauss_torch import (
    C51Loss,
    CategoricalHead,
    CategoricalProjection,
    HLGaussLoss,
    TwoHotLoss,
)
from hlgauss_torch import functional as F
from hlgauss_torch._validation import check_same_device, check_support_device

pytestmark = pytest.mark.usefixtures("loss_backend")

K = 51
FIX = r"loss_fn\.to\(\w+\.device\)"

# (module, call) pairs: each call uses the module's support buffers on inputs made on `device`.
Call = Callable[[nn.Module, str], Tensor]


def _logits(n: int, device: str, *shape: int) -> Tensor:
    return torch.randn(n, *shape, K, device=device)


def _probs(n: int, device: str) -> Tensor:
    return torch.softmax(torch.randn(n, K), -1).to(device)


CASES: dict[str, tuple[Callable[[], nn.Module], Call]] = {
    "hl_gauss_loss": (
        lambda: HLGaussLoss(0.0, 100.0, K),
        lambda m, d: m(_logits(32, d), torch.rand(32, device=d)),
    ),
    "hl_gauss_loss_large_batch": (
        lambda: HLGaussLoss(0.0, 100.0, K),
        lambda m, d: m(_logits(4096, d), torch.rand(4096, device=d)),
    ),
    "hl_gauss_loss_truncate": (
        lambda: HLGaussLoss(0.0, 100.0, K, out_of_range="truncate"),
        lambda m, d: m(_logits(32, d), torch.rand(32, device=d)),
    ),
    "two_hot_loss": (
        lambda: TwoHotLoss(0.0, 100.0, K),
        lambda m, d: m(_logits(32, d), torch.rand(32, device=d)),
    ),
    "two_hot_loss_large_batch": (
        lambda: TwoHotLoss(0.0, 100.0, K),
        lambda m, d: m(_logits(4096, d), torch.rand(4096, device=d)),
    ),
    "hl_gauss_value": (
        lambda: HLGaussLoss(0.0, 100.0, K),
        lambda m, d: m.value_from_logits(_logits(8, d)),
    ),
    "two_hot_value_no_grad_large": (
        lambda: TwoHotLoss(0.0, 100.0, K),
        lambda m, d: _no_grad(lambda: m.value_from_logits(_logits(256, d, 2))),
    ),
    "c51_value": (lambda: C51Loss(0.0, 100.0, K), lambda m, d: m.value_from_logits(_logits(8, d))),
    "hl_gauss_transform_to_probs": (
        lambda: HLGaussLoss(0.0, 100.0, K),
        lambda m, d: m.transform_to_probs(torch.rand(8, device=d)),
    ),
    "two_hot_transform_to_probs": (
        lambda: TwoHotLoss(0.0, 100.0, K),
        lambda m, d: m.transform_to_probs(torch.rand(8, device=d)),
    ),
    "transform_from_probs": (
        lambda: HLGaussLoss(0.0, 100.0, K),
        lambda m, d: m.transform_from_probs(_probs(8, d)),
    ),
    "c51_project": (
        lambda: C51Loss(0.0, 100.0, K),
        lambda m, d: m.project(
            _probs(8, d), torch.ones(8, device=d), 0.99, torch.zeros(8, device=d)
        ),
    ),
    "categorical_projection": (
        lambda: CategoricalProjection(0.0, 100.0, K),
        lambda m, d: m(_probs(8, d), torch.ones(8, device=d), 0.99, torch.zeros(8, device=d)),
    ),
    "head_value_from_logits": (
        lambda: CategoricalHead(4, torch.linspace(0.0, 100.0, K), n_outputs=2),
        lambda m, d: m.value_from_logits(_logits(8, d, 2)),
    ),
}


def _no_grad(f: Callable[[], Tensor]) -> Tensor:
    with torch.no_grad():
        return f()


@backend_independent
@pytest.mark.parametrize("case", list(CASES))
def test_module_left_on_another_device_raises_naming_the_fix(case: str) -> None:
    make, call = CASES[case]
    module = make().to("meta")  # built, then moved away from the inputs' device (CPU)
    with pytest.raises(RuntimeError, match=FIX) as info:
        call(module, "cpu")
    assert "is on meta" in str(info.value) and "cpu" in str(info.value)


@backend_independent
@pytest.mark.parametrize("case", list(CASES))
def test_inputs_on_another_device_than_the_module_raise_naming_the_fix(case: str) -> None:
    make, call = CASES[case]
    with pytest.raises(RuntimeError, match=FIX):
        call(make(), "meta")  # module on CPU, inputs elsewhere (a GPU's logits, say)


@pytest.mark.parametrize("case", list(CASES))
def test_module_on_the_inputs_device_works(case: str) -> None:
    make, call = CASES[case]
    module = copy.deepcopy(make()).to("cpu")
    assert torch.isfinite(call(module, "cpu")).all()


@backend_independent
@pytest.mark.parametrize("loss_cls", [HLGaussLoss, TwoHotLoss])
@pytest.mark.parametrize("name", ["target", "weight", "mask"])
def test_target_weight_or_mask_on_another_device_than_the_logits_raise(
    loss_cls: type[nn.Module], name: str
) -> None:
    loss_fn = loss_cls(0.0, 100.0, K)
    inputs = {
        "target": torch.rand(32) * 100,
        "weight": torch.ones(32),
        "mask": torch.ones(32, dtype=torch.bool),
    }
    inputs[name] = inputs[name].to("meta")
    with pytest.raises(
        RuntimeError,
        match=rf"{name} is on meta but logits are on cpu.*"
        rf"`{name}\.to\(logits\.device\)`",
    ):
        loss_fn(torch.randn(32, K), inputs["target"], weight=inputs["weight"], mask=inputs["mask"])


@backend_independent
def test_c51_target_probs_on_another_device_than_the_logits_raise() -> None:
    with pytest.raises(RuntimeError, match=r"target_probs are on meta but logits are on cpu"):
        C51Loss(0.0, 100.0, K)(torch.randn(4, K), _probs(4, "meta"))


@backend_independent
@pytest.mark.parametrize("name", ["rewards", "discounts", "dones"])
def test_projection_inputs_on_another_device_than_next_probs_raise(name: str) -> None:
    args = {"rewards": torch.ones(4), "discounts": torch.full((4,), 0.99), "dones": torch.zeros(4)}
    args[name] = args[name].to("meta")
    with pytest.raises(RuntimeError, match=rf"{name} are on meta but next_probs are on cpu"):
        F.categorical_projection(
            _probs(4, "cpu"),
            args["rewards"],
            args["discounts"],
            args["dones"],
            torch.linspace(0.0, 1.0, K),
        )


@backend_independent
def test_a_zero_dim_cpu_tensor_goes_with_inputs_on_any_device() -> None:
    # as in PyTorch's own ops: a 0-d CPU tensor is a scalar, read on the host without a sync
    logits = torch.zeros(K, device="meta")
    check_same_device(logits, "logits", target=torch.tensor(1.0), weight=None)
    with pytest.raises(RuntimeError, match="target is on cpu"):
        check_same_device(logits, "logits", target=torch.ones(1))
    with pytest.raises(RuntimeError, match="the support"):  # a 0-d support is still a buffer
        check_support_device(logits, torch.tensor(1.0), "edges", "logits")


def test_functional_callers_get_the_same_error() -> None:
    edges = torch.linspace(0.0, 1.0, K + 1, device="meta")
    with pytest.raises(RuntimeError, match=r"logits are on cpu but the support \(edges\)"):
        F.hl_gauss_loss(torch.randn(4, K), torch.rand(4), edges, sigma=0.02)
    with pytest.raises(RuntimeError, match=r"target is on cpu but the support \(edges\)"):
        F.hl_gauss_probs(torch.rand(4), edges, sigma=0.02)
