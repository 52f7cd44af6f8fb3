"""Non-stationary targets of growing magnitude (paper §5.2.3 and Appendix C).

The synthetic task of Lyle et al. 2024 as the paper runs it: a small CNN fits
``y = sin(1e5 f_rand(x)) + b`` where ``f_rand`` is a freshly initialised copy of the same CNN,
for the sequence of phases ``b = 0, 8, 16, 24, 32`` (a new ``f_rand`` per phase), with L2
regression, Two-Hot and HL-Gauss (support [-40, 40], 101 bins, sigma = 0.75 bins). The paper
reports the MSE of each phase: regression loses its ability to fit as ``b`` grows, the
classification losses do not.

CIFAR-10 cannot be downloaded here: the inputs are scikit-learn's bundled 8x8 ``digits``
images (1797 of them), which keeps the task a memorisation task of high-frequency targets, as
in the paper. Budgets: full mode 1500 Adam steps (batch 512, lr 1e-3) per phase, 5 seeds;
the paper used 5000 steps and 30 seeds on CIFAR-10.

Run: ``python -m benchmarks.nonstationarity [--quick]`` (resumable: finished (loss, seed)
runs are kept under ``results/nonstationarity/raw``).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from benchmarks._common import RawStore, environment, progress, quick_mode, write_outputs
from hlgauss_torch import HLGaussLoss, TwoHotLoss

BIASES = (0.0, 8.0, 16.0, 24.0, 32.0)
LOSSES = ("l2", "two_hot", "hl_gauss")
V_MIN, V_MAX, BINS = -40.0, 40.0, 101


def make_cnn(out: int) -> nn.Module:
    return nn.Sequential(
        nn.Conv2d(1, 16, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(16, 32, 3, padding=1),
        nn.ReLU(),
        nn.MaxPool2d(2),
        nn.Flatten(),
        nn.Linear(32 * 4 * 4, 128),
        nn.ReLU(),
        nn.Linear(128, out),
    )


def load_images() -> torch.Tensor:
    from sklearn.datasets import load_digits

    x = load_digits().images.astype(np.float32) / 16.0
    return torch.from_numpy(x).unsqueeze(1)  # (1797, 1, 8, 8)


def run(loss_name: str, seed: int, steps: int, batch: int) -> dict[str, Any]:
    torch.manual_seed(seed)
    x = load_images()
    if loss_name == "l2":
        model, loss_fn = make_cnn(1), None
    else:
        loss_fn = (
            HLGaussLoss(V_MIN, V_MAX, BINS)
            if loss_name == "hl_gauss"
            else TwoHotLoss(V_MIN, V_MAX, BINS)
        )
        model = make_cnn(BINS)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def predict(inp: torch.Tensor) -> torch.Tensor:
        out = model(inp)
        return out.squeeze(-1) if loss_fn is None else loss_fn.value_from_logits(out)

    curves, finals = [], []
    for phase, b in enumerate(BIASES):
        gen = torch.Generator().manual_seed(10_000 * seed + phase)
        target_net = make_cnn(1)
        for p in target_net.parameters():  # a fresh random target network per phase
            p.data = torch.randn(p.shape, generator=gen) * (1.0 / max(1, p[0].numel()) ** 0.5)
        with torch.no_grad():
            y = torch.sin(1e5 * target_net(x).squeeze(-1)) + b
        curve = []
        for step in range(steps):
            idx = torch.randint(0, len(x), (batch,))
            out = model(x[idx])
            if loss_fn is None:
                loss = F.mse_loss(out.squeeze(-1), y[idx])
            else:
                loss = loss_fn(out, y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % max(1, steps // 20) == 0 or step == steps - 1:
                with torch.no_grad():
                    curve.append((step, F.mse_loss(predict(x), y).item()))
        curves.append(curve)
        finals.append(curve[-1][1])
    return {
        "loss": loss_name,
        "seed": seed,
        "biases": BIASES,
        "final_mse": finals,
        "curves": curves,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", type=int, default=None)
    args = ap.parse_args(argv)
    quick = quick_mode(args.quick)
    steps, batch = (60, 128) if quick else (1500, 512)
    seeds = range(args.seeds if args.seeds else (1 if quick else 5))
    torch.set_num_threads(1)
    store = RawStore("nonstationarity", quick)
    plan = [(lo, s) for s in seeds for lo in LOSSES]
    todo = [(lo, s) for lo, s in plan if not store.has(f"{lo}_{s}")]
    start = time.perf_counter()
    for loss_name, seed in progress(todo, total=len(todo), desc="nonstationarity"):
        store.save(f"{loss_name}_{seed}", run(loss_name, seed, steps, batch))
    records = store.load_all()
    summary = {}
    for lo in LOSSES:
        m = np.array([r["final_mse"] for r in records if r["loss"] == lo])
        if m.size:
            summary[lo] = {
                "mean": m.mean(0).tolist(),
                "sem": (m.std(0) / np.sqrt(len(m))).tolist(),
                "seeds": len(m),
            }
    lines = [
        "# Non-stationary targets (paper §5.2.3)",
        "",
        f"Final MSE on all images at the end of each phase (mean ± s.e.m. over seeds); "
        f"{steps} Adam steps per phase, batch {batch}; inputs: sklearn digits 8x8.",
        "",
        "| loss | " + " | ".join(f"b = {b:g}" for b in BIASES) + " | seeds |",
        "|---|" + "---|" * (len(BIASES) + 1),
    ]
    for lo, s in summary.items():
        cells = " | ".join(f"{m:.3f} ± {e:.3f}" for m, e in zip(s["mean"], s["sem"]))
        lines.append(f"| {lo} | {cells} | {s['seeds']} |")
    payload = {
        "script": "benchmarks/nonstationarity.py",
        "command": "python -m benchmarks.nonstationarity",
        "plan": {"planned": len(plan), "done": sum(store.has(f"{lo}_{s}") for lo, s in plan)},
        "config": {
            "steps_per_phase": steps,
            "batch": batch,
            "biases": BIASES,
            "support": [V_MIN, V_MAX, BINS],
            "lr": 1e-3,
            "optimizer": "Adam",
            "inputs": "sklearn digits 8x8 (CIFAR-10 unavailable offline)",
        },
        "environment": environment(),
        "summary": summary,
        "runs": records,
        "wall_s_this_invocation": time.perf_counter() - start,
    }
    full = args.seeds in (None, 1 if quick else 5)
    stem = write_outputs(
        "nonstationarity",
        quick,
        payload,
        "\n".join(lines) + "\n",
        store,
        complete=full,
        command="python -m benchmarks.nonstationarity",
    )
    plot(records, stem.with_suffix(".png"))
    print("\n".join(lines))


def plot(records: list[dict[str, Any]], path: Any) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.2))
    colors = {"l2": "tab:orange", "two_hot": "tab:green", "hl_gauss": "tab:blue"}
    for lo in LOSSES:
        runs = [r for r in records if r["loss"] == lo]
        if not runs:
            continue
        steps = [s for c in runs[0]["curves"] for s, _ in c]
        offset = np.concatenate(
            [
                [i * (runs[0]["curves"][0][-1][0] + 1)] * len(c)
                for i, c in enumerate(runs[0]["curves"])
            ]
        )
        mse = np.mean([[v for c in r["curves"] for _, v in c] for r in runs], axis=0)
        ax.plot(np.asarray(steps) + offset, mse, color=colors[lo], label=lo)
    ax.set_yscale("log")
    ax.set_xlabel("gradient step (phases b = 0, 8, 16, 24, 32)")
    ax.set_ylabel("MSE (all images)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
