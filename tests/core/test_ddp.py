"""DistributedDataParallel: two CPU processes with the gloo backend get the
same gradients as one process on the whole batch."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from hlgauss_torch import C51Loss, CategoricalHead, HLGaussLoss, TwoHotLoss

pytestmark = pytest.mark.slow

WORLD = 2
BATCH = 8
K = 21


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _data() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "x": torch.randn(BATCH, 6, generator=g),
        "y": torch.randn(BATCH, generator=g) * 4,
        "q": torch.softmax(torch.randn(BATCH, K, generator=g), -1),
        "r": torch.randn(BATCH, generator=g),
        "d": (torch.rand(BATCH, generator=g) < 0.3).float(),
    }


def _losses() -> dict[str, torch.nn.Module]:
    return {
        "hl_gauss": HLGaussLoss(-5.0, 5.0, K),
        "two_hot": TwoHotLoss(-5.0, 5.0, K),
        "c51": C51Loss(-5.0, 5.0, K),
    }


def _grads(model: torch.nn.Module, loss_fn: torch.nn.Module, name: str, sl: slice) -> list:  # type: ignore[type-arg]
    data = _data()
    logits = model(data["x"][sl])
    if name == "c51":
        target = loss_fn.project(data["q"][sl], data["r"][sl], 0.99, data["d"][sl])
    else:
        target = data["y"][sl]
    loss_fn(logits, target).backward()
    return [p.grad.detach().clone() for p in model.parameters()]


def _make_head(loss_fn: torch.nn.Module) -> CategoricalHead:
    torch.manual_seed(1)
    return CategoricalHead.for_loss(6, loss_fn)


def _worker(rank: int, port: int, out_dir: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=WORLD
    )
    try:
        per = BATCH // WORLD
        sl = slice(rank * per, (rank + 1) * per)
        result = {}
        for name, loss_fn in _losses().items():
            model = torch.nn.parallel.DistributedDataParallel(_make_head(loss_fn))
            result[name] = _grads(model, loss_fn, name, sl)
        torch.save(result, Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_ddp_gradients_equal_single_process(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip("torch.distributed with gloo is not available")
    if "GLOO_SOCKET_IFNAME" not in os.environ:  # loopback only: nothing leaves the machine
        monkeypatch.setenv("GLOO_SOCKET_IFNAME", "lo")
    ctx = mp.spawn(_worker, args=(_free_port(), str(tmp_path)), nprocs=WORLD, join=False)
    deadline = time.monotonic() + 120
    while not ctx.join(timeout=5):
        if time.monotonic() > deadline:
            for p in ctx.processes:
                p.kill()
            pytest.fail("DDP workers did not finish within 120 s")
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]
    for name, loss_fn in _losses().items():
        single = _grads(_make_head(loss_fn), loss_fn, name, slice(0, BATCH))
        for r in range(WORLD):
            for g_ddp, g_one in zip(ranks[r][name], single):
                torch.testing.assert_close(g_ddp, g_one, rtol=1e-5, atol=1e-7)
        # the two halves alone differ from the whole batch: the all-reduce did something
        half = _grads(_make_head(loss_fn), loss_fn, name, slice(0, BATCH // WORLD))
        assert not torch.allclose(half[0], single[0])
