"""Exact support growth: predictions, losses, gradients, optimizer state and training runs.

Every test runs on both backends (the native kernels and pure PyTorch).

Tolerances. Growth adds bins whose total probability is at most ``max_prob`` (1e-9 by
default) at the reference logits, so in exact arithmetic a prediction moves by at most
``max_prob * span`` and a cross-entropy against a target with no mass on the new bins by at
most ``max_prob``. In float64 the tests check those bounds themselves. In float32 the readouts
are only exact to their rounding: the softmax and the sum over the centres are reductions over
``K + n`` instead of ``K`` entries, which may round differently, so float32 tests allow
``1e-6`` relative plus a few float32 ulps of the support's largest centre.
"""

from __future__ import annotations

import copy
import io
import math
from collections.abc import Callable, Iterator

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
from hlgauss_torch.growth import (
    SupportGrower,
    SupportGrowth,
    bins_to_cover,
    grow_support,
    support_from_rewards,
)
from hlgauss_torch.support import padded_range

pytestmark = pytest.mark.usefixtures("loss_backend")

LO, HI, K, A, IN = -10.0, 10.0, 40, 2, 16
KINDS = ("hl_gauss", "two_hot", "c51")


def make_loss(kind: str, lo: float = LO, hi: float = HI, k: int = K) -> nn.Module:
    if kind == "hl_gauss":
        return HLGaussLoss(lo, hi, k)
    if kind == "two_hot":
        return TwoHotLoss(lo, hi, k)
    return C51Loss(lo, hi, k)


def width(loss: nn.Module) -> float:
    return (loss.max_value - loss.min_value) / (
        loss.num_bins if isinstance(loss, HLGaussLoss) else loss.num_bins - 1
    )


def make_net(loss: nn.Module, head: bool, dtype: torch.dtype = torch.float32) -> nn.Sequential:
    last: nn.Module = (
        CategoricalHead.for_loss(IN, loss, n_outputs=A)
        if head
        else nn.Linear(IN, A * loss.num_bins)
    )
    net = nn.Sequential(nn.Linear(5, IN), nn.Tanh(), last).to(dtype)
    linear = net[-1].linear if head else net[-1]
    with torch.no_grad():  # spread the logits, as in a trained model, not a near-uniform one
        linear.weight.mul_(20.0)
    return net


def logits_of(net: nn.Sequential, x: Tensor, k: int) -> Tensor:
    return net(x).reshape(x.shape[0], A, k)


def targets_for(kind: str, loss: nn.Module, n: int, dtype: torch.dtype) -> Tensor:
    """Targets whose target distribution is the same on the grown support.

    HL-Gauss: at least 8 sigma inside the ends (the Gaussian's mass beyond an end is then
    below 1e-15); Two-Hot: anywhere in the support, ends included; C51: given probabilities,
    padded with zeros on the new bins (see ``pad_probs``).
    """
    g = torch.Generator().manual_seed(1)
    if kind == "hl_gauss":
        inner = 8.0 * loss.sigma
        u = torch.rand(n, A, generator=g, dtype=torch.float64)
        return (LO + inner + u * (HI - LO - 2 * inner)).to(dtype)
    if kind == "two_hot":
        u = torch.rand(n, A, generator=g, dtype=torch.float64)
        u[0] = torch.tensor([0.0, 1.0], dtype=torch.float64)  # both ends
        return (LO + u * (HI - LO)).to(dtype)
    return torch.softmax(torch.randn(n, A, K, generator=g, dtype=torch.float64), -1).to(dtype)


def pad_probs(probs: Tensor, below: int, above: int) -> Tensor:
    return torch.nn.functional.pad(probs, (below, above))


def loss_value(
    kind: str, loss: nn.Module, logits: Tensor, target: Tensor, below: int, above: int, grown: bool
) -> Tensor:
    if kind == "c51" and grown:
        target = pad_probs(target, below, above)
    return loss(logits, target)


def grads(net: nn.Module) -> list[Tensor]:
    return [p.grad.detach().clone() for p in net.parameters() if p.grad is not None]


# ------------------------------------------------------------------------------------------
# exactness of predictions, losses and gradients
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("head", [False, True], ids=["linear", "head"])
@pytest.mark.parametrize(("below", "above"), [(0, 7), (5, 0), (3, 9)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_growth_keeps_predictions_losses_and_gradients(
    kind: str, head: bool, below: int, above: int, dtype: torch.dtype
) -> None:
    torch.manual_seed(0)
    loss = make_loss(kind).to(dtype)
    net = make_net(loss, head, dtype)
    x = torch.randn(64, 5, dtype=dtype)
    target = targets_for(kind, loss, 64, dtype)

    logits = logits_of(net, x, K)
    value = loss.value_from_logits(logits).detach()
    before = loss_value(kind, loss, logits, target, below, above, grown=False)
    before.backward()
    g_before = grads(net)
    net.zero_grad(set_to_none=True)
    span_before = (loss.min_value, loss.max_value)
    w = width(loss)

    g = grow_support(loss, net[-1], below=below, above=above, logits=net(x))
    k = K + below + above
    assert loss.num_bins == g.num_bins == k
    assert g.below == below and g.above == above and len(g.new_bias) == A
    assert g.min_value == pytest.approx(span_before[0] - below * w, abs=1e-5)
    assert g.max_value == pytest.approx(span_before[1] + above * w, abs=1e-5)
    assert loss.min_value == pytest.approx(g.min_value) and loss.max_value == pytest.approx(
        g.max_value
    )

    logits = logits_of(net, x, k)
    new_value = loss.value_from_logits(logits).detach()
    after = loss_value(kind, loss, logits, target, below, above, grown=True)
    after.backward()
    g_after = grads(net)

    span = g.max_value - g.min_value
    if dtype == torch.float64:  # the bounds themselves
        assert float((new_value - value).abs().max()) <= 1e-9 * span * (1 + 1e-6)
        assert abs(float((after - before).detach())) <= 1e-9 * (1 + 1e-6)
        atol_v, atol_l = 0.0, 0.0
    else:
        atol_v = 4 * torch.finfo(torch.float32).eps * max(abs(g.min_value), abs(g.max_value))
        atol_l = 4 * torch.finfo(torch.float32).eps * float(before.detach().abs())
    torch.testing.assert_close(new_value, value, rtol=1e-6, atol=max(atol_v, 1e-12))
    torch.testing.assert_close(after.detach(), before.detach(), rtol=1e-6, atol=atol_l)

    # gradients: the body's unchanged, the old rows' unchanged, the new rows' at most ~max_prob
    *body_after, w_after, b_after = g_after
    *body_before, w_before, b_before = g_before
    for ga, gb in zip(body_after, body_before):
        torch.testing.assert_close(ga, gb, rtol=1e-5, atol=1e-6 * float(gb.abs().max()))
    rows = torch.zeros(A, k, dtype=torch.bool)
    rows[:, below : below + K] = True
    rows = rows.reshape(-1)
    torch.testing.assert_close(
        w_after[rows], w_before, rtol=1e-5, atol=1e-6 * float(w_before.abs().max())
    )
    torch.testing.assert_close(
        b_after[rows], b_before, rtol=1e-5, atol=1e-6 * float(b_before.abs().max())
    )
    # d loss / d new logit = probability of the new bin (<= max_prob) averaged over the batch
    assert float(b_after[~rows].abs().max()) <= 1e-9
    assert float(w_after[~rows].abs().max()) <= 1e-9 * float(net[1](net[0](x)).detach().abs().max())


@backend_independent
@pytest.mark.parametrize("kind", KINDS)
def test_grown_support_is_the_old_one_with_bins_of_its_width_at_the_ends(kind: str) -> None:
    loss = make_loss(kind)
    own = loss.edges.clone() if kind == "hl_gauss" else loss.centers.clone()
    centers = loss.centers.clone()
    w = width(loss)
    grow_support(loss, nn.Linear(IN, A * K), below=2, above=3)
    new = loss.edges if kind == "hl_gauss" else loss.centers
    assert torch.equal(new[2 : 2 + own.numel()], own)  # the old bins keep their exact values
    assert torch.equal(loss.centers[2 : 2 + K], centers)
    steps = torch.diff(new.double())
    torch.testing.assert_close(steps, torch.full_like(steps, w), rtol=0, atol=1e-5)
    if kind == "hl_gauss":  # sigma stays in value units: the same number of bin widths
        assert loss.sigma == pytest.approx(0.75 * w)
        assert loss.sigma_ratio == pytest.approx(0.75)


def test_head_follows_its_loss_and_keeps_its_layout() -> None:
    torch.manual_seed(0)
    loss = HLGaussLoss(0.0, 10.0, 20)
    head = CategoricalHead.for_loss(IN, loss, n_outputs=3)
    x = torch.randn(4, IN)
    before = head.value_from_logits(head(x)).detach()
    grow_support(loss, head, above=5, logits=head(x))
    assert head.num_bins == 25 and head(x).shape == (4, 3, 25)
    assert torch.equal(head.centers, loss.centers)
    torch.testing.assert_close(head.value_from_logits(head(x)).detach(), before)
    single = CategoricalHead.for_loss(IN, loss)  # n_outputs=None: (*batch, K) logits
    grow_support(loss, single, below=1)
    assert single(x).shape == (4, 26)


@backend_independent
def test_default_reference_is_the_bias() -> None:
    """Without ``logits``, the new rows sit ``log(n / max_prob)`` below the bias's logsumexp."""
    layer = nn.Linear(IN, A * K)
    bias = layer.bias.detach().double().view(A, K).clone()
    g = grow_support(HLGaussLoss(LO, HI, K), layer, above=4, max_prob=1e-6)
    expected = torch.logsumexp(bias, -1) - math.log(4 / 1e-6)
    torch.testing.assert_close(torch.tensor(g.new_bias, dtype=torch.float64), expected)
    grown = layer.bias.detach().view(A, K + 4)
    assert torch.equal(grown[:, :K], bias.float())
    torch.testing.assert_close(
        grown[:, K:].double(), expected[:, None].expand(A, 4), atol=1e-6, rtol=0
    )
    assert torch.equal(layer.weight.detach().view(A, K + 4, IN)[:, K:], torch.zeros(A, 4, IN))


# ------------------------------------------------------------------------------------------
# optimizers and copies
# ------------------------------------------------------------------------------------------

OPTIMIZERS: dict[str, Callable[[list[nn.Parameter]], torch.optim.Optimizer]] = {
    "adam": lambda p: torch.optim.Adam(p, lr=1e-3),
    "adamw_amsgrad": lambda p: torch.optim.AdamW(p, lr=1e-3, amsgrad=True),
    "sgd_momentum": lambda p: torch.optim.SGD(p, lr=1e-2, momentum=0.9),
    "rmsprop": lambda p: torch.optim.RMSprop(p, lr=1e-3, momentum=0.5),
    "adagrad": lambda p: torch.optim.Adagrad(p, lr=1e-2, initial_accumulator_value=0.1),
}
STATE_KEYS = {
    "adam": ("exp_avg", "exp_avg_sq"),
    "adamw_amsgrad": ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"),
    "sgd_momentum": ("momentum_buffer",),
    "rmsprop": ("square_avg", "momentum_buffer"),
    "adagrad": ("sum",),
}


@pytest.mark.parametrize("name", list(OPTIMIZERS))
def test_optimizer_state_grows_with_the_rows(name: str) -> None:
    torch.manual_seed(0)
    loss = HLGaussLoss(LO, HI, K)
    net = make_net(loss, head=False)
    opt = OPTIMIZERS[name](list(net.parameters()))
    x = torch.randn(32, 5)
    y = torch.rand(32, A) * 10 - 5
    for _ in range(3):
        opt.zero_grad()
        loss(logits_of(net, x, K), y).backward()
        opt.step()
    last = net[-1]
    old_state = {
        n: {k: v.clone() for k, v in opt.state[p].items()}
        for n, p in (("weight", last.weight), ("bias", last.bias))
    }
    body = list(net[0].parameters())
    grow_support(loss, last, below=2, above=3, optimizers=[opt], logits=net(x))

    group_params = [p for group in opt.param_groups for p in group["params"]]
    assert group_params[:2] == body and all(a is b for a, b in zip(group_params, body))
    assert group_params[2] is last.weight and group_params[3] is last.bias
    assert len(opt.state) == 4 and all(p in opt.state for p in net.parameters())
    fill = 0.1 if name == "adagrad" else 0.0
    for n, p in (("weight", last.weight), ("bias", last.bias)):
        state = opt.state[p]
        for key in STATE_KEYS[name]:
            value = state[key]
            assert value.shape == p.shape, key
            rows = value.reshape(A, K + 5, -1)
            old = old_state[n][key].reshape(A, K, -1)
            assert torch.equal(rows[:, 2 : 2 + K], old), key
            assert torch.all(rows[:, :2] == fill) and torch.all(rows[:, 2 + K :] == fill), key
        if "step" in state:
            assert torch.equal(
                torch.as_tensor(state["step"]), torch.as_tensor(old_state[n]["step"])
            )
    opt.zero_grad()
    loss(logits_of(net, x, K + 5), y).backward()
    opt.step()  # steps on the grown state
    opt.load_state_dict(copy.deepcopy(opt.state_dict()))  # and round-trips it


def test_a_live_graph_from_before_growth_does_not_break_the_next_backward() -> None:
    """Training loops keep the last loss (and its graph) alive while the next step runs."""
    loss = TwoHotLoss(LO, HI, K)
    net = make_net(loss, head=False)
    opt = torch.optim.Adam(net.parameters())
    x, y = torch.randn(8, 5), torch.zeros(8, A)
    last_loss = loss(logits_of(net, x, K), y)
    last_loss.backward()
    opt.step()
    grow_support(loss, net[-1], above=3, optimizers=[opt])
    step_loss = loss(logits_of(net, x, K + 3), y)
    step_loss.backward()  # the old graph still references the old parameters
    opt.step()
    assert last_loss.grad_fn is not None


def test_gradients_held_at_growth_grow_with_zeros() -> None:
    loss = HLGaussLoss(LO, HI, K)
    layer = nn.Linear(IN, A * K)
    loss(layer(torch.randn(4, IN)).view(4, A, K), torch.zeros(4, A)).backward()
    old = layer.weight.grad.clone()
    grow_support(loss, layer, below=1)
    grad = layer.weight.grad.view(A, K + 1, IN)
    assert torch.equal(grad[:, 1:], old.view(A, K, IN))
    assert torch.all(grad[:, 0] == 0)


def test_copies_get_the_same_rows_and_support_holders_the_same_support() -> None:
    torch.manual_seed(0)
    loss = C51Loss(LO, HI, K)
    projection = CategoricalProjection(LO, HI, K)
    online = make_net(loss, head=True)
    target = copy.deepcopy(online)
    with torch.no_grad():
        target[0].weight.add_(0.1)  # a target network a few updates behind
    x = torch.randn(16, 5)
    before = loss.value_from_logits(logits_of(target, x, K)).detach()
    g = grow_support(loss, online[-1], above=6, copies=[target[-1], projection], logits=online(x))
    assert torch.equal(projection.centers, loss.centers)
    assert target[-1].num_bins == K + 6 and torch.equal(target[-1].centers, loss.centers)
    new_rows = target[-1].linear.bias.detach().view(A, K + 6)[:, K:]
    assert torch.equal(new_rows, online[-1].linear.bias.detach().view(A, K + 6)[:, K:])
    torch.testing.assert_close(
        new_rows[:, 0].double(), torch.tensor(g.new_bias, dtype=torch.float64)
    )
    after = loss.value_from_logits(logits_of(target, x, K + 6)).detach()
    torch.testing.assert_close(after, before, rtol=1e-6, atol=1e-5)
    # the projection onto the grown support keeps returns the old one could not hold
    next_probs = online[-1].probs_from_logits(logits_of(online, x, K + 6))[:, 0]
    proj = projection(next_probs, torch.full((16,), 2.0), 0.99, torch.zeros(16))
    assert proj.shape == (16, K + 6)


def test_an_ensemble_grows_with_one_bias_below_every_members_logits() -> None:
    """Two critics on one loss (and their targets): the new rows, the same everywhere, lie
    ``log(n / max_prob)`` below the smaller logsumexp of the two critics' reference logits."""
    torch.manual_seed(0)
    loss = HLGaussLoss(LO, HI, K)
    critics = [make_net(loss, head=False) for _ in range(2)]
    targets = [copy.deepcopy(c) for c in critics]
    x = torch.randn(32, 5)
    with torch.no_grad():
        critics[1][-1].bias.sub_(8.0)  # the second critic's logits sit far lower
    refs = [c(x) for c in critics]
    before = [loss.value_from_logits(logits_of(c, x, K)).detach() for c in (*critics, *targets)]
    g = grow_support(
        loss,
        critics[0][-1],
        above=5,
        copies=[critics[1][-1], *(t[-1] for t in targets)],
        logits=refs,
    )
    lse = torch.stack([torch.logsumexp(r.double().view(-1, A, K), -1).amin(0) for r in refs])
    expected = lse.amin(0) - math.log(5 / 1e-9)
    torch.testing.assert_close(torch.tensor(g.new_bias, dtype=torch.float64), expected)
    for net, v in zip((*critics, *targets), before):
        after = loss.value_from_logits(logits_of(net, x, K + 5)).detach()
        torch.testing.assert_close(after, v, rtol=1e-6, atol=1e-5)
    layer = nn.Linear(IN, K)
    other = nn.Linear(IN, K)
    with torch.no_grad():
        other.bias.sub_(5.0)
    lower = float(torch.logsumexp(other.bias.detach().double(), 0))
    g = grow_support(HLGaussLoss(LO, HI, K), layer, below=1, copies=[other])
    assert g.new_bias[0] == pytest.approx(lower - math.log(1 / 1e-9))  # below the copy's bias
    with pytest.raises(ValueError, match="logits is an empty list"):
        grow_support(HLGaussLoss(LO, HI, K), nn.Linear(IN, K), above=1, logits=[])


@backend_independent
def test_hl_gauss_with_a_projection_of_its_centres_as_copy() -> None:
    loss = HLGaussLoss(LO, HI, K)
    projection = CategoricalProjection(centers=loss.centers)
    grow_support(loss, nn.Linear(IN, K), below=2, copies=[projection])
    assert torch.equal(projection.centers, loss.centers)


def test_grown_model_round_trips_its_state_dicts_mid_training() -> None:
    """Model, loss and optimizer saved after growth load into a fresh model grown the same way
    (``SupportGrowth`` repeats the growth) and continue bit for bit."""

    def build() -> tuple[HLGaussLoss, nn.Sequential, torch.optim.Optimizer]:
        torch.manual_seed(0)
        loss = HLGaussLoss(LO, HI, K)
        net = make_net(loss, head=True)
        return loss, net, torch.optim.AdamW(net.parameters(), lr=1e-3)

    def step(loss: HLGaussLoss, net: nn.Sequential, opt: torch.optim.Optimizer, i: int) -> None:
        x = torch.randn(32, 5, generator=torch.Generator().manual_seed(i))
        y = 4 * torch.tanh(x[:, :A]) + (6.0 if i >= 5 else 0.0)
        opt.zero_grad()
        loss(logits_of(net, x, loss.num_bins), y).backward()
        opt.step()

    loss, net, opt = build()
    for i in range(5):
        step(loss, net, opt, i)
    g = grow_support(loss, net[-1], above=10, optimizers=[opt], logits=net(torch.randn(8, 5)))
    for i in range(5, 8):
        step(loss, net, opt, i)
    buffer = io.BytesIO()
    torch.save(
        {"net": net.state_dict(), "loss": loss.state_dict(), "opt": opt.state_dict()}, buffer
    )
    for i in range(8, 11):
        step(loss, net, opt, i)

    loss2, net2, opt2 = build()
    g2 = grow_support(
        loss2, net2[-1], below=g.below, above=g.above, optimizers=[opt2], new_bias=g.new_bias
    )
    assert g2 == g
    buffer.seek(0)
    saved = torch.load(buffer, weights_only=True)
    net2.load_state_dict(saved["net"])
    loss2.load_state_dict(saved["loss"])
    opt2.load_state_dict(saved["opt"])
    for i in range(8, 11):
        step(loss2, net2, opt2, i)
    for a, b in zip(net.state_dict().values(), net2.state_dict().values()):
        assert torch.equal(a, b)
    assert torch.equal(loss.edges, loss2.edges) and loss.sigma == loss2.sigma


# ------------------------------------------------------------------------------------------
# a training run grown at a fixed step agrees with the run started on the grown support
# ------------------------------------------------------------------------------------------

STEPS, GROW_AT, ABOVE = 300, 40, 12


def _train(
    kind: str,
    opt_name: str,
    dtype: torch.dtype,
    grown_from_start: SupportGrowth | None,
    max_prob: float = 1e-9,
) -> tuple[nn.Module, nn.Sequential, SupportGrowth | None]:
    """Regression towards ``6 tanh(x)`` that moves up by 6 at ``GROW_AT`` (past the old top).

    Without ``grown_from_start`` the run starts on ``[LO, HI]`` and grows ``ABOVE`` bins at
    ``GROW_AT``; with it, the run starts on the grown support, the old rows initialised as
    the first run's and the new rows at zero weight and the first run's new bias.
    """
    torch.manual_seed(0)
    loss = make_loss(kind).to(dtype)
    net = nn.Sequential(nn.Linear(5, IN), nn.Tanh(), nn.Linear(IN, A * K)).to(dtype)
    if grown_from_start is not None:
        grow_support(loss, net[-1], above=ABOVE, new_bias=grown_from_start.new_bias)
    make = {
        "adam": lambda p: torch.optim.Adam(p, lr=1e-2),
        "sgd": lambda p: torch.optim.SGD(p, lr=0.05, momentum=0.9),
    }[opt_name]
    opt = make(net.parameters())
    growth = None
    for t in range(STEPS):
        x = torch.randn(64, 5, generator=torch.Generator().manual_seed(t), dtype=dtype)
        if t == GROW_AT and grown_from_start is None:
            growth = grow_support(
                loss, net[-1], above=ABOVE, optimizers=[opt], logits=net(x), max_prob=max_prob
            )
        y = 6 * torch.tanh(x[:, :A]) + (6.0 if t >= GROW_AT else 0.0)
        if kind == "c51":  # C51 against the two-hot projection of the regression target
            y = loss.transform_to_probs(y)
        opt.zero_grad()
        loss(logits_of(net, x, loss.num_bins), y).backward()
        opt.step()
    return loss, net, growth


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Small networks train fastest on one thread (more only oversubscribe a shared runner)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.usefixtures("one_thread")
@pytest.mark.parametrize(
    ("kind", "opt_name", "dtype", "max_prob"),
    [
        pytest.param("hl_gauss", "adam", torch.float32, 1e-13, id="hl_gauss-adam-f32"),
        pytest.param("hl_gauss", "adam", torch.float64, 1e-13, id="hl_gauss-adam-f64"),
        pytest.param("hl_gauss", "adam", torch.float32, 1e-9, id="hl_gauss-adam-f32-default"),
        pytest.param("two_hot", "sgd", torch.float64, 1e-9, id="two_hot-sgd-f64"),
        pytest.param("c51", "adam", torch.float32, 1e-13, id="c51-adam-f32"),
    ],
)
def test_growth_at_a_fixed_step_agrees_with_the_run_started_grown(
    kind: str, opt_name: str, dtype: torch.dtype, max_prob: float
) -> None:
    """The run grown at ``GROW_AT`` and the run started grown (same initial old rows; new
    rows at zero weight and the first run's new bias) agree after ``STEPS`` steps.

    Before the growth step they differ only through the new bins of the run started grown:
    their probability, at most ``max_prob`` at the growth step's reference logits, and their
    updates. SGD moves those rows by about ``lr * max_prob`` a step. Adam normalises their
    gradients (about ``max_prob`` times the features) against its ``eps`` (1e-8), so it moves
    them by about ``lr * max_prob / eps`` a step: 0.1 lr with the default ``max_prob`` of
    1e-9, which after the growth step makes the two runs learn the new bins from slightly
    different weights. So the Adam runs grow with ``max_prob = 1e-13`` (1e-5 lr a step) for
    the tight check, and one run checks the default.

    Measured relative differences of the predictions (to the largest one): 1e-9 (float64,
    SGD), 5e-8 (float64, Adam), 2e-7 to 3e-7 in float32 (a few ulps: the two runs round
    differently from the first step, their reductions being over ``K + n`` instead of ``K``
    bins), and 4e-4 with Adam at the default ``max_prob``. The tolerances, 1e-5 (2e-3 for
    the default Adam run), are well above those and far below what a mistake does to these
    runs, whose targets move by 6 into the new bins after the growth step: new rows at a bias
    of -5 in both runs (not low enough) differ by 9e-2, an optimizer left out of the growth
    by 4.
    """
    loss_a, net_a, growth = _train(kind, opt_name, dtype, None, max_prob)
    assert growth is not None
    loss_b, net_b, _ = _train(kind, opt_name, dtype, growth)
    assert torch.equal(loss_a.centers, loss_b.centers)
    x = torch.randn(256, 5, generator=torch.Generator().manual_seed(999), dtype=dtype)
    k = K + ABOVE
    with torch.no_grad():
        logits_a = logits_of(net_a, x, k)
        va = loss_a.value_from_logits(logits_a)
        vb = loss_b.value_from_logits(logits_of(net_b, x, k))
        new_mass = loss_a.probs_from_logits(logits_a)[..., K:].sum(-1)
    assert float(new_mass.max()) > 0.01  # the new bins were learned: the check covers them
    tol = 2e-3 if opt_name == "adam" and max_prob > 1e-12 else 1e-5
    scale = float(va.abs().max())
    torch.testing.assert_close(va, vb, rtol=0, atol=tol * scale)
    if tol < 1e-4:
        for pa, pb in zip(net_a[0].parameters(), net_b[0].parameters()):
            torch.testing.assert_close(
                pa, pb, rtol=0, atol=10 * tol * float(pb.detach().abs().max())
            )


# ------------------------------------------------------------------------------------------
# bins_to_cover
# ------------------------------------------------------------------------------------------


@backend_independent
def test_bins_to_cover_counts_whole_bins_plus_the_margin() -> None:
    loss = HLGaussLoss(0.0, 10.0, 10)
    assert bins_to_cover(loss, 0.0, 10.0) == (0, 0)
    assert bins_to_cover(loss, -0.01, 10.0) == (1, 0)
    assert bins_to_cover(loss, 2.0, 13.0, margin=2) == (0, 5)
    two_hot = TwoHotLoss(0.0, 10.0, 11)  # centres 1 apart
    assert bins_to_cover(two_hot, -2.5, 10.5) == (3, 1)
    with pytest.raises(ValueError, match="low must be <= high"):
        bins_to_cover(loss, 3.0, 2.0)
    with pytest.raises(ValueError, match="finite"):
        bins_to_cover(loss, 0.0, math.inf)
    with pytest.raises(ValueError, match="margin must be >= 0"):
        bins_to_cover(loss, 0.0, 1.0, margin=-1)


@backend_independent
def test_bins_to_cover_shares_a_cap_between_the_sides() -> None:
    loss = HLGaussLoss(0.0, 10.0, 10)
    assert bins_to_cover(loss, -3.0, 13.0, max_bins=16) == (3, 3)  # room for all
    assert bins_to_cover(loss, -3.0, 13.0, max_bins=14) == (2, 2)
    assert bins_to_cover(loss, -1.0, 13.0, max_bins=14) == (1, 3)
    assert bins_to_cover(loss, -1.0, 13.0, max_bins=10) == (0, 0)  # at the cap already
    with pytest.raises(ValueError, match="max_bins=9 is below the support's 10 bins"):
        bins_to_cover(loss, 0.0, 1.0, max_bins=9)


@backend_independent
def test_support_from_rewards_pads_the_return_range() -> None:
    assert support_from_rewards(0.0, 1.0, 0.99, 51) == padded_range(0.0, 100.0, 51)
    lo, hi = support_from_rewards(-1.0, 1.0, 0.9, 21, horizon=10, n_sigma=0.0)
    assert (lo, hi) == pytest.approx((-6.513215599, 6.513215599))
    assert support_from_rewards(0.0, 0.0, 0.99, 51) == padded_range(-1.0, 1.0, 51)
    with pytest.raises(ValueError, match="reward_max=inf is not finite"):
        support_from_rewards(0.0, math.inf, 0.99, 51)
    with pytest.raises(ValueError, match="reward_min=nan is not finite"):
        support_from_rewards(math.nan, 1.0, 0.99, 51)


# ------------------------------------------------------------------------------------------
# SupportGrower: automatic growth up to a cap
# ------------------------------------------------------------------------------------------


@backend_independent
def test_grower_grows_past_the_threshold_with_margin_and_min_step() -> None:
    loss, layer = HLGaussLoss(0.0, 10.0, 20), nn.Linear(IN, 20)  # bins 0.5 wide
    grower = SupportGrower(max_bins=100, threshold=0.05, margin=2, min_step=0.0)
    assert grower.update(loss, layer, fraction=0.05, low=0.0, high=11.0) is None  # not past
    g = grower.update(loss, layer, fraction=0.06, low=0.0, high=11.0)
    assert g is not None and (g.below, g.above) == (0, 4)  # 2 bins to 11, then the margin
    assert loss.max_value == pytest.approx(12.0) and layer.out_features == 24
    stepped = SupportGrower(max_bins=100, margin=0, min_step=0.5)
    g = stepped.update(loss, layer, fraction=0.5, low=-0.1, high=12.0)
    assert g is not None and (g.below, g.above) == (12, 0)  # at least half the 24 bins
    assert grower.history == [grower.history[0]] and stepped.history == [g]
    assert not grower.capped and not stepped.capped


@backend_independent
def test_grower_stops_at_the_cap_and_says_so() -> None:
    loss, layer = TwoHotLoss(0.0, 10.0, 11), nn.Linear(IN, 11)  # centres 1 apart
    grower = SupportGrower(max_bins=15, margin=0, min_step=0.0)
    g = grower.update(loss, layer, fraction=0.3, low=-2.0, high=16.0)
    assert g is not None and (g.below, g.above) == (1, 3) and grower.capped  # 2:6 needed
    assert loss.num_bins == 15
    assert grower.update(loss, layer, fraction=0.3, low=-2.0, high=16.0) is None
    assert grower.capped and loss.num_bins == 15 and len(grower.history) == 1
    assert grower.update(loss, layer, fraction=0.0, low=0.0, high=1.0) is None
    assert not grower.capped


@backend_independent
def test_grower_refuses_a_cap_below_the_initial_bins_and_bad_settings() -> None:
    loss = HLGaussLoss(LO, HI, K)
    with pytest.raises(ValueError, match="max_bins=30 is below the support's 40 bins"):
        SupportGrower(max_bins=30).update(loss, nn.Linear(IN, K), fraction=0.5, low=0, high=20)
    with pytest.raises(ValueError, match="max_bins=30 is below the support's 40 bins"):
        SupportGrower(max_bins=30).check(K)
    with pytest.raises(ValueError, match="max_bins must be >= 0"):
        SupportGrower(max_bins=-1)
    with pytest.raises(ValueError, match=r"threshold must be in \[0, 1\)"):
        SupportGrower(max_bins=80, threshold=1.0)
    with pytest.raises(ValueError, match=r"min_step must be in \[0, 1\]"):
        SupportGrower(max_bins=80, min_step=-0.1)


@pytest.mark.usefixtures("one_thread")
def test_grower_keeps_rising_targets_inside_the_support() -> None:
    """A regression whose targets climb from about 0 to about 30 on a support of [-5, 5]:
    with the grower, the support follows and the predictions reach the targets (without it
    they would stop at 5, 25 below)."""
    torch.manual_seed(0)
    loss = HLGaussLoss(-5.0, 5.0, 20)
    net = nn.Sequential(nn.Linear(5, IN), nn.Tanh(), nn.Linear(IN, loss.num_bins))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    grower = SupportGrower(max_bins=200)
    for t in range(600):
        x = torch.randn(64, 5, generator=torch.Generator().manual_seed(t))
        y = torch.tanh(x[:, 0]) + 30.0 * min(t / 300, 1.0)
        inside = (y >= loss.min_value) & (y <= loss.max_value)
        grower.update(
            loss,
            net[-1],
            fraction=1.0 - float(inside.float().mean()),
            low=float(y.min()),
            high=float(y.max()),
            optimizers=[opt],
            logits=net(x),
        )
        opt.zero_grad()
        loss(net(x), y).backward()
        opt.step()
    assert loss.max_value > 31.0 and len(grower.history) >= 2
    with torch.no_grad():
        pred = loss.value_from_logits(net(x))
    assert float((pred - y).abs().mean()) < 1.0


# ------------------------------------------------------------------------------------------
# bad input: a clear error, and nothing changed
# ------------------------------------------------------------------------------------------


def _unchanged(loss: nn.Module, layer: nn.Linear, edges: Tensor, weight: Tensor) -> None:
    assert torch.equal(loss.edges, edges) and layer.weight is weight


@backend_independent
def test_a_layer_whose_width_does_not_match_its_loss_is_refused() -> None:
    loss = HLGaussLoss(LO, HI, K)
    edges = loss.edges.clone()
    layer = nn.Linear(IN, 2 * K + 1)
    weight = layer.weight
    with pytest.raises(ValueError, match=r"81 outputs, not a multiple of the loss's 40 bins"):
        grow_support(loss, layer, above=2)
    _unchanged(loss, layer, edges, weight)
    layer = nn.Linear(IN, 3 * K)
    with pytest.raises(ValueError, match=r"n_outputs \* K = 2 \* 40 = 80"):
        grow_support(loss, layer, above=2, n_outputs=2)
    head = CategoricalHead(IN, torch.linspace(0, 1, K + 1), n_outputs=2)
    with pytest.raises(ValueError, match="CategoricalHead over 41 bins but the loss has 40"):
        grow_support(loss, head, above=2)
    with pytest.raises(ValueError, match="n_outputs=3 but the head has n_outputs=2"):
        grow_support(HLGaussLoss(LO, HI, 41), head, above=2, n_outputs=3)
    assert torch.equal(loss.edges, edges)


@backend_independent
def test_negative_or_non_integer_counts_are_refused() -> None:
    loss = HLGaussLoss(LO, HI, K)
    layer = nn.Linear(IN, K)
    with pytest.raises(ValueError, match="below must be >= 0"):
        grow_support(loss, layer, below=-1, above=3)
    with pytest.raises(ValueError, match="above must be >= 0"):
        grow_support(loss, layer, above=-2)
    with pytest.raises(TypeError, match="above must be an integer, got float"):
        grow_support(loss, layer, above=2.0)  # type: ignore[arg-type]
    assert loss.num_bins == K and layer.out_features == K


@backend_independent
@pytest.mark.parametrize("side", ["below", "above"])
def test_a_non_uniform_support_is_refused(side: str) -> None:
    loss = HLGaussLoss(edges=[0.0, 1.0, 2.0, 4.0, 8.0])
    layer = nn.Linear(IN, 4)
    edges, weight = loss.edges.clone(), layer.weight
    with pytest.raises(ValueError, match="cannot grow a non-uniform support"):
        grow_support(loss, layer, **{side: 1})
    _unchanged(loss, layer, edges, weight)
    with pytest.raises(ValueError, match=r"Support\.from_centers"):
        grow_support(TwoHotLoss(centers=[0.0, 1.0, 3.0]), nn.Linear(IN, 3), above=1)


@backend_independent
def test_other_bad_input_is_refused_before_anything_changes() -> None:
    loss = HLGaussLoss(LO, HI, K)
    layer = nn.Linear(IN, A * K)
    edges, weight = loss.edges.clone(), layer.weight
    with pytest.raises(TypeError, match="loss must be an HLGaussLoss, TwoHotLoss or C51Loss"):
        grow_support(nn.MSELoss(), layer, above=1)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"layer must be the nn\.Linear"):
        grow_support(loss, nn.Sequential(layer), above=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="the layer has no bias"):
        grow_support(loss, nn.Linear(IN, K, bias=False), above=1)
    with pytest.raises(ValueError, match="copies\\[0\\] maps 16 -> 40 features"):
        grow_support(loss, layer, above=1, copies=[nn.Linear(IN, K)])
    with pytest.raises(ValueError, match="copies\\[0\\] is the layer"):
        grow_support(loss, layer, above=1, copies=[layer])
    with pytest.raises(ValueError, match=r"copies\[0\] is a CategoricalProjection on other bins"):
        grow_support(loss, layer, above=1, copies=[CategoricalProjection(0.0, 1.0, K)])
    with pytest.raises(ValueError, match="max_prob must be in"):
        grow_support(loss, layer, above=1, max_prob=0.0)
    with pytest.raises(ValueError, match="new_bias or logits"):
        grow_support(loss, layer, above=1, new_bias=-30.0, logits=torch.zeros(1, A * K))
    with pytest.raises(ValueError, match=r"logits have shape \(1, 7\)"):
        grow_support(loss, layer, above=1, logits=torch.zeros(1, 7))
    with pytest.raises(ValueError, match="new_bias must be a finite number or 2"):
        grow_support(loss, layer, above=1, new_bias=[1.0, 2.0, 3.0])
    _unchanged(loss, layer, edges, weight)


def test_optimizer_state_that_cannot_grow_is_refused_before_anything_changes() -> None:
    loss = HLGaussLoss(LO, HI, K)
    layer = nn.Linear(IN, A * K)
    opt = torch.optim.Adafactor(layer.parameters(), lr=1e-2)  # factored second moments
    loss(layer(torch.randn(4, IN)).view(4, A, K), torch.zeros(4, A)).backward()
    opt.step()
    edges, weight = loss.edges.clone(), layer.weight
    with pytest.raises(ValueError, match="cannot extend Adafactor's state"):
        grow_support(loss, layer, above=2, optimizers=[opt])
    _unchanged(loss, layer, edges, weight)


@backend_independent
def test_no_growth_changes_nothing() -> None:
    loss = TwoHotLoss(LO, HI, K)
    layer = nn.Linear(IN, K)
    weight = layer.weight
    g = grow_support(loss, layer)
    assert g == SupportGrowth(0, 0, K, LO, HI, ())
    assert layer.weight is weight and loss.num_bins == K
