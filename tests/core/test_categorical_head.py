"""CategoricalHead: shapes, readouts from logits, gradients, errors and its starting value."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from hlgauss_torch import C51Loss, CategoricalHead, HLGaussLoss, TwoHotLoss, init_categorical_bias_

LO, HI, K = 0.0, 100.0, 51

# ------------------------------------------------------------------------------------------
# readouts from logits (an nn.Sequential ending in the head returns logits)
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_outputs", [None, 1, 3])
def test_readouts_from_a_sequentials_logits_match_the_losses_readouts(
    n_outputs: int | None,
) -> None:
    torch.manual_seed(0)
    loss_fn = HLGaussLoss(-5.0, 5.0, 21)
    body = nn.Sequential(nn.Linear(6, 16), nn.ReLU())
    head = CategoricalHead.for_loss(16, loss_fn, n_outputs=n_outputs)
    model = nn.Sequential(body, head)
    x = torch.randn(4, 7, 6)
    logits = model(x)
    value = head.value_from_logits(logits)
    assert value.shape == logits.shape[:-1]
    torch.testing.assert_close(value, loss_fn.value_from_logits(logits))
    probs = head.probs_from_logits(logits)
    torch.testing.assert_close(probs, loss_fn.probs_from_logits(logits))
    torch.testing.assert_close(probs.sum(-1), torch.ones(logits.shape[:-1]))
    value.sum().backward()  # differentiable
    assert head.linear.weight.grad is not None


def test_readouts_from_logits_refuse_logits_of_another_shape() -> None:
    head = CategoricalHead(8, torch.linspace(0.0, 1.0, 5), n_outputs=3)
    flat = head.linear(torch.randn(2, 8))  # (2, 15): not viewed as (2, 3, 5)
    with pytest.raises(ValueError, match=r"\(2, 15\).*\('\*batch', 3, 5\)"):
        head.value_from_logits(flat)
    with pytest.raises(ValueError, match=r"\('\*batch', 3, 5\)"):
        head.probs_from_logits(torch.randn(2, 4, 5))
    with pytest.raises(ValueError, match=r"\('\*batch', 5\)"):
        CategoricalHead(8, torch.linspace(0.0, 1.0, 5)).value_from_logits(torch.randn(2, 4))


def test_probs_from_logits_compute_in_at_least_float32() -> None:
    head = CategoricalHead(8, torch.linspace(0.0, 1.0, 5))
    assert head.probs_from_logits(torch.randn(2, 5, dtype=torch.bfloat16)).dtype == torch.float32
    assert head.probs_from_logits(torch.randn(2, 5, dtype=torch.float64)).dtype == torch.float64


# ------------------------------------------------------------------------------------------
# the starting value
# ------------------------------------------------------------------------------------------

LOSSES = {
    "hl_gauss": lambda: HLGaussLoss(LO, HI, K),
    "two_hot": lambda: TwoHotLoss(LO, HI, K),
    "c51": lambda: C51Loss(LO, HI, K),
}
# inside, on an atom, between atoms, and at and near both ends
VALUES = [50.0, 10.0, 37.3, 0.0, 0.5, 1.7, 98.9, 99.99, 100.0]


def _start(head_logits: torch.Tensor, loss: nn.Module) -> torch.Tensor:
    return loss.value_from_logits(head_logits).detach().double()  # type: ignore[operator]


@pytest.mark.parametrize("loss_name", list(LOSSES))
@pytest.mark.parametrize("value", VALUES)
@pytest.mark.parametrize("n_outputs", [None, 1, 4])
def test_initial_readout_is_the_value_within_the_losss_representation_error(
    loss_name: str, value: float, n_outputs: int | None
) -> None:
    loss = LOSSES[loss_name]()
    min_prob = 1e-6
    layer = nn.Linear(16, (n_outputs or 1) * K)
    init_categorical_bias_(layer, loss, value, n_outputs=n_outputs, min_prob=min_prob)
    logits = layer(torch.zeros(3, 16))  # the readout of the bias alone
    if n_outputs is not None:
        logits = logits.view(3, n_outputs, K)
    got = _start(logits, loss)
    # the loss's own readout of its target at the value (HL-Gauss: biased near the ends)
    own = float(loss.transform_from_probs(loss.transform_to_probs(torch.tensor([value]))))
    floor_error = K * min_prob * (HI - LO)
    torch.testing.assert_close(got, torch.full_like(got, own), rtol=0, atol=floor_error + 1e-4)
    represented = loss_name != "hl_gauss" or 8.0 <= value <= 92.0
    if represented and 0.01 <= value <= 99.99:  # exact where the loss represents the value
        torch.testing.assert_close(got, torch.full_like(got, value), rtol=0, atol=1e-4)


@pytest.mark.parametrize("loss_name", list(LOSSES))
def test_each_output_starts_at_its_own_value(loss_name: str) -> None:
    loss = LOSSES[loss_name]()
    values = torch.tensor([10.0, 42.0, 61.25, 90.0])
    layer = nn.Linear(8, 4 * K)
    init_categorical_bias_(layer, loss, values)  # n_outputs inferred: 4 * K outputs
    got = _start(layer(torch.zeros(1, 8)).view(1, 4, K), loss)
    torch.testing.assert_close(got[0], values.double(), rtol=0, atol=1e-4)


def test_initial_logits_are_finite_and_every_bin_keeps_the_floor() -> None:
    layer = nn.Linear(8, K)
    bias = init_categorical_bias_(layer, TwoHotLoss(LO, HI, K), 50.0, min_prob=1e-4)
    assert bias is layer.bias and layer.bias.requires_grad  # set in place, still trainable
    probs = torch.softmax(bias.detach().double(), -1)
    assert torch.isfinite(bias).all()
    assert float(probs.min()) == pytest.approx(1e-4, rel=1e-4)


def test_the_head_starts_at_init_value() -> None:
    torch.manual_seed(0)
    loss = HLGaussLoss(LO, HI, K)
    x = torch.zeros(2, 32)
    head = CategoricalHead.for_loss(32, loss, n_outputs=3, init_value=20.0)  # HL-Gauss target
    torch.testing.assert_close(
        head.value_from_logits(head(x)), torch.full((2, 3), 20.0), rtol=0, atol=1e-3
    )
    per_action = CategoricalHead.for_loss(32, loss, n_outputs=3, init_value=[10.0, 20.0, 30.0])
    torch.testing.assert_close(
        per_action.value_from_logits(per_action(x))[0], torch.tensor([10.0, 20.0, 30.0])
    )
    on_centers = CategoricalHead(32, loss.centers, init_value=33.3)  # two-hot on the centres
    torch.testing.assert_close(
        on_centers.value_from_logits(on_centers(x)), torch.full((2,), 33.3), rtol=0, atol=1e-3
    )
    # weights as PyTorch initialises them: the prediction moves with W x, by under a bin
    features = torch.relu(torch.randn(256, 32, generator=torch.Generator().manual_seed(0)))
    assert (
        float((head.value_from_logits(head(features)).detach() - 20.0).abs().mean()) < (HI - LO) / K
    )


def test_by_default_a_head_starts_near_the_middle_of_the_support() -> None:
    torch.manual_seed(0)
    head = CategoricalHead.for_loss(64, HLGaussLoss(LO, HI, K), n_outputs=2)
    start = head.value_from_logits(head(torch.relu(torch.randn(128, 64)))).detach()
    assert float((start - 50.0).abs().max()) < 10.0  # where an MSE head starts near 0


def test_starting_value_errors() -> None:
    loss = HLGaussLoss(LO, HI, K)
    with pytest.raises(ValueError, match=r"outside the support \[0, 100\]"):
        init_categorical_bias_(nn.Linear(4, K), loss, 150.0)
    with pytest.raises(ValueError, match="outside the support"):
        init_categorical_bias_(nn.Linear(4, K), loss, float("nan"))
    with pytest.raises(ValueError, match=r"outside the support \[0.980392, 99.0196\]"):
        init_categorical_bias_(nn.Linear(4, K), loss.centers, 0.5)  # centres span less
    with pytest.raises(ValueError, match="has no bias"):
        init_categorical_bias_(nn.Linear(4, K, bias=False), loss, 5.0)
    with pytest.raises(ValueError, match="bias=True"):
        CategoricalHead.for_loss(4, loss, bias=False, init_value=5.0)
    with pytest.raises(ValueError, match="n_outputs=3 but the bias has 102 entries"):
        init_categorical_bias_(nn.Linear(4, 2 * K), loss, 5.0, n_outputs=3)
    with pytest.raises(ValueError, match="1-D bias of n_outputs \\* 51 entries"):
        init_categorical_bias_(nn.Linear(4, 50), loss, 5.0)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        init_categorical_bias_(nn.Linear(4, 2 * K), loss, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="min_prob must be in"):
        init_categorical_bias_(nn.Linear(4, K), loss, 5.0, min_prob=1.0 / K)
    with pytest.raises(TypeError, match="transform_to_probs"):
        init_categorical_bias_(nn.Linear(4, K), nn.MSELoss(), 5.0)


def test_a_bias_on_the_meta_device_is_left_for_later() -> None:
    centers = torch.linspace(0.0, 1.0, 5)  # values to validate; the head's buffers go to meta
    with torch.device("meta"):
        head = CategoricalHead(4, centers, init_value=0.5)
    assert head.linear.bias is not None and head.linear.bias.device.type == "meta"


# ------------------------------------------------------------------------------------------
# CategoricalHead
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("loss_cls", [HLGaussLoss, TwoHotLoss, C51Loss])
def test_head_shapes_and_readout(loss_cls) -> None:  # type: ignore[no-untyped-def]
    torch.manual_seed(0)
    loss = loss_cls(-5.0, 5.0, 21)
    head = CategoricalHead.for_loss(16, loss, n_outputs=3)
    x = torch.randn(2, 7, 16)
    logits = head(x)
    assert logits.shape == (2, 7, 3, 21)
    torch.testing.assert_close(head.value_from_logits(head(x)), loss.value_from_logits(logits))
    manual = (torch.softmax(logits.double(), -1) * loss.centers.double()).sum(-1)
    torch.testing.assert_close(
        head.value_from_logits(logits).double(), manual, rtol=1e-6, atol=1e-6
    )
    probs = head.probs_from_logits(logits)
    assert probs.shape == logits.shape
    torch.testing.assert_close(probs.sum(-1), torch.ones(2, 7, 3))
    flat = CategoricalHead.for_loss(16, loss)
    assert flat(x).shape == (2, 7, 21) and flat.value_from_logits(flat(x)).shape == (2, 7)
    # the loss accepts the head's output directly
    assert loss_cls is C51Loss or torch.isfinite(loss(logits, torch.randn(2, 7, 3)))


def test_head_gradient_flows_and_buffers() -> None:
    head = CategoricalHead(4, torch.linspace(0, 1, 5), n_outputs=2)
    v = head.value_from_logits(head(torch.randn(3, 4)))
    v.sum().backward()
    assert head.linear.weight.grad is not None and head.linear.weight.grad.abs().sum() > 0
    assert "centers" in dict(head.named_buffers())
    assert head.double().centers.dtype == torch.float64
    assert "n_outputs=2" in repr(head) and "num_bins=5" in repr(head)


def test_head_errors() -> None:
    with pytest.raises(ValueError, match="centers"):
        CategoricalHead(4, [1.0])
    with pytest.raises(ValueError, match="n_outputs"):
        CategoricalHead(4, [0.0, 1.0], n_outputs=0)
    with pytest.raises(TypeError, match="centers"):
        CategoricalHead.for_loss(4, torch.nn.MSELoss())
