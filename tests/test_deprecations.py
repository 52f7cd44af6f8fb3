"""Old spellings keep working for one release, each with a DeprecationWarning naming the new one;
the new spellings warn about nothing, and state dicts saved under the old buffer names load."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import pytest
import torch

from hlgauss_torch import C51Loss, CategoricalHead, CategoricalProjection, HLGaussLoss, TwoHotLoss
from hlgauss_torch import functional as F

K = 11
EDGES = torch.linspace(-5.0, 5.0, K + 1)
CENTERS = torch.linspace(-5.0, 5.0, K)
LOSSES: dict[str, Callable[[], Any]] = {
    "hl_gauss": lambda: HLGaussLoss(-5.0, 5.0, K),
    "two_hot": lambda: TwoHotLoss(-5.0, 5.0, K),
    "c51": lambda: C51Loss(-5.0, 5.0, K),
}


def _deprecated(new: str) -> Any:
    """Expects one DeprecationWarning whose message names ``new``."""
    return pytest.warns(DeprecationWarning, match=f"use {new}")


# ------------------------------------------------------------------------------------------
# attributes and readouts
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "old", "new"),
    [
        (LOSSES["hl_gauss"], "support", "edges"),
        (LOSSES["two_hot"], "support", "centers"),
        (LOSSES["c51"], "support", "centers"),
        (lambda: CategoricalProjection(-5.0, 5.0, K), "atoms", "centers"),
    ],
    ids=["hl_gauss.support", "two_hot.support", "c51.support", "projection.atoms"],
)
def test_old_attribute_reads_and_writes_the_new_one(make: Any, old: str, new: str) -> None:
    module = make()
    with _deprecated(f".{new}"):
        assert getattr(module, old) is getattr(module, new)
    wider = getattr(module, new) * 2
    with _deprecated(f".{new}"):
        setattr(module, old, wider)
    assert torch.equal(getattr(module, new), wider)
    assert old not in dict(module.named_buffers())


@pytest.mark.parametrize("name", list(LOSSES))
def test_loss_value_is_value_from_logits(name: str) -> None:
    loss = LOSSES[name]()
    logits = torch.randn(4, K)
    with _deprecated(r"value_from_logits\(logits\)"):
        old = loss.value(logits)
    assert torch.equal(old, loss.value_from_logits(logits))


def test_head_feature_readouts_name_the_logits_readouts() -> None:
    head = CategoricalHead(6, CENTERS, n_outputs=2)
    x = torch.randn(3, 6)
    with _deprecated(r"head.value_from_logits\(head\(x\)\)"):
        value = head.value(x)
    torch.testing.assert_close(value, head.value_from_logits(head(x)))
    with _deprecated(r"head.probs_from_logits\(head\(x\)\)"):
        probs = head.probs(x)
    torch.testing.assert_close(probs, head.probs_from_logits(head(x)))


# ------------------------------------------------------------------------------------------
# constructor and function arguments
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cls", "new", "bins"),
    [
        (HLGaussLoss, "edges", EDGES),
        (TwoHotLoss, "centers", CENTERS),
        (C51Loss, "centers", CENTERS),
        (CategoricalProjection, "centers", CENTERS),
    ],
)
def test_support_keyword_is_the_new_bins_keyword(cls: Any, new: str, bins: torch.Tensor) -> None:
    with _deprecated(f"{new}="):
        old = cls(support=bins)
    assert torch.equal(getattr(old, new), bins)
    with pytest.raises(TypeError, match=f"pass only {new}="):
        cls(support=bins, **{new: bins})


def test_functional_locations_keyword_is_centers() -> None:
    y = torch.tensor([0.3, -2.0])
    with _deprecated("centers="):
        probs = F.two_hot_probs(y, locations=CENTERS)
    assert torch.equal(probs, F.two_hot_probs(y, CENTERS))
    logits = torch.randn(2, K)
    with _deprecated("centers="):
        loss = F.two_hot_loss(logits, y, locations=CENTERS)
    assert torch.equal(loss, F.two_hot_loss(logits, y, CENTERS))
    q = torch.softmax(torch.randn(2, K), -1)
    r, dones = torch.ones(2), torch.zeros(2)
    with _deprecated("centers="):
        target = F.categorical_projection(q, r, 0.9, dones, locations=CENTERS)
    assert torch.equal(target, F.categorical_projection(q, r, 0.9, dones, CENTERS))


@pytest.mark.parametrize(
    ("args", "name", "expected"),
    [
        ((0.05,), "sigma", {"sigma": 0.05}),
        ((None, 0.5), "sigma=None, sigma_ratio", {"sigma": 0.5 * 10.0 / K}),
        ((None, 0.75, "sum"), "sigma=None, sigma_ratio=0.75, reduction", {"reduction": "sum"}),
    ],
)
def test_hl_gauss_positional_arguments_keep_their_meaning(
    args: tuple[Any, ...], name: str, expected: dict[str, Any]
) -> None:
    with _deprecated(f"{name}="):
        loss = HLGaussLoss(-5.0, 5.0, K, *args)
    for attr, value in expected.items():
        assert getattr(loss, attr) == pytest.approx(value)


def test_a_string_where_hl_gauss_takes_sigma_names_reduction() -> None:
    # the 4th positional argument of HLGaussLoss is sigma; of the other losses, reduction
    with pytest.raises(TypeError, match=r"reduction='sum' by keyword"):
        HLGaussLoss(-5.0, 5.0, K, "sum")  # type: ignore[misc]


@pytest.mark.parametrize("cls", [TwoHotLoss, C51Loss])
def test_two_hot_and_c51_positional_reduction_keeps_its_meaning(cls: Any) -> None:
    with _deprecated("reduction='sum'"):
        loss = cls(-5.0, 5.0, K, "sum")
    assert loss.reduction == "sum"


def test_positional_arguments_beyond_the_old_signature_are_refused() -> None:
    with pytest.raises(TypeError, match="at most"):
        TwoHotLoss(-5.0, 5.0, K, "sum", "raise")  # type: ignore[misc]
    with pytest.raises(TypeError, match="positional argument"):
        CategoricalProjection(-5.0, 5.0, K, CENTERS)  # type: ignore[misc]
    with pytest.raises(TypeError, match="multiple values for argument 'reduction'"):
        TwoHotLoss(-5.0, 5.0, K, "sum", reduction="none")  # type: ignore[misc]


def test_head_positional_n_outputs_and_bias_keep_their_meaning() -> None:
    with _deprecated("n_outputs=3"):
        head = CategoricalHead(6, CENTERS, 3)  # type: ignore[misc]
    assert head.n_outputs == 3
    with _deprecated("n_outputs=2, bias=False"):
        head = CategoricalHead.for_loss(6, TwoHotLoss(-5.0, 5.0, K), 2, False)  # type: ignore[misc]
    assert head.n_outputs == 2 and head.linear.bias is None


def test_the_new_spellings_warn_about_nothing() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        logits = torch.randn(4, K)
        for loss in (
            HLGaussLoss(edges=EDGES, sigma=0.3, reduction="sum"),
            TwoHotLoss(centers=CENTERS, reduction="sum"),
            C51Loss(centers=CENTERS, reduction="sum"),
        ):
            loss.value_from_logits(logits)
            loss.probs_from_logits(logits)
            loss.transform_from_probs(loss.transform_to_probs(torch.zeros(4)))
            loss.out_of_support_fraction(torch.zeros(4))
            CategoricalHead.for_loss(6, loss, n_outputs=2, bias=True, init_value=1.0)
        CategoricalProjection(centers=CENTERS).centers  # noqa: B018


# ------------------------------------------------------------------------------------------
# state dicts saved under the old buffer names
# ------------------------------------------------------------------------------------------


def _old_state(name: str, edges: torch.Tensor, centers: torch.Tensor) -> dict[str, Any]:
    """A state dict as the losses saved it when their bins were the ``support`` buffer."""
    if name == "hl_gauss":
        extra = {"sigma": 0.4, "uniform": False, "kind": "hl_gauss"}
        return {"support": edges, "centers": (edges[1:] + edges[:-1]) / 2, "_extra_state": extra}
    state: dict[str, Any] = {"support": centers, "centers": centers.clone()}
    if name == "two_hot":
        state["_extra_state"] = {"uniform": False, "kind": "two_hot"}
    return state


@pytest.mark.parametrize("name", list(LOSSES))
def test_old_state_dicts_load_into_the_new_buffers(name: str) -> None:
    edges = torch.tensor([-3.0, -1.0, 0.0, 0.5, 2.0, 6.0])
    centers = torch.tensor([-3.0, -1.0, 0.0, 0.5, 2.0, 6.0])
    fresh = {
        "hl_gauss": lambda: HLGaussLoss(0.0, 1.0, 5),
        "two_hot": lambda: TwoHotLoss(0.0, 1.0, 6),
        "c51": lambda: C51Loss(0.0, 1.0, 6),
    }[name]()
    model = torch.nn.Sequential(fresh)
    old = {f"0.{k}": v for k, v in _old_state(name, edges, centers).items()}
    model.load_state_dict(old)  # strict: every old key is used, none is missing
    if name == "hl_gauss":
        ref: Any = HLGaussLoss(edges=edges, sigma=0.4)
        assert torch.equal(fresh.edges, edges)
    else:
        ref = type(fresh)(centers=centers)
        assert torch.equal(fresh.centers, centers)
    assert set(fresh.state_dict()) == set(ref.state_dict())
    logits, y = torch.randn(7, ref.num_bins), torch.linspace(-4.0, 7.0, 7)
    torch.testing.assert_close(fresh.value_from_logits(logits), ref.value_from_logits(logits))
    target = ref.transform_to_probs(y) if name == "c51" else y
    torch.testing.assert_close(fresh(logits, target), ref(logits, target), rtol=0, atol=0)


def test_old_projection_state_dict_loads_into_centers() -> None:
    centers = torch.tensor([-2.0, 0.0, 1.0, 5.0])
    proj = CategoricalProjection(0.0, 1.0, 4)
    proj.load_state_dict({"atoms": centers})
    assert torch.equal(proj.centers, centers)


def test_old_spellings_still_compile_with_fullgraph() -> None:
    loss = HLGaussLoss(0.0, 1.0, 11)
    logits = torch.randn(4, 11)

    def old_readout(x: torch.Tensor) -> torch.Tensor:
        return loss.value(x) + 0 * loss.support.sum()

    compiled = torch.compile(old_readout, fullgraph=True, backend="eager")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # traced code gives no warning, so cannot break
        torch.testing.assert_close(compiled(logits), loss.value_from_logits(logits))
    with pytest.warns(DeprecationWarning, match="value_from_logits"):
        loss.value(logits)  # eager calls still warn


def test_uniform_locations_is_uniform_centers_under_its_old_name() -> None:
    from hlgauss_torch.support import uniform_centers, uniform_locations

    with pytest.warns(DeprecationWarning, match="use uniform_centers instead") as caught:
        old = uniform_locations(-1.0, 1.0, 5)
    assert caught[0].filename == __file__  # points at the caller's line
    assert torch.equal(old, uniform_centers(-1.0, 1.0, 5))
