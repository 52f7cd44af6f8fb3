"""Robustness to noisy targets (paper §5.2.1), on a supervised regression task.

Labels of ``make_friedman1`` (see ``benchmarks/_regression.py``) get Gaussian noise of
standard deviation ``scale * std(y)`` for ``scale`` in 0, 0.25, 0.5, 1, 2; the held-out RMSE is
measured against the clean targets. MSE vs HL-Gauss vs Two-Hot, same MLP, optimiser and epochs;
51 bins on the clean-target range padded by 25 % (noisy labels beyond it are clipped by the
classification losses, which is part of what is being tested). The paper's own §5.2.1
experiments add noise in offline RL and by sticky actions; this is the supervised analogue.

Run: ``python -m benchmarks.noisy_targets [--quick]`` (resumable).
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks._common import RawStore, environment, progress, quick_mode, write_outputs
from benchmarks._regression import dataset, fit, mean_sem, support

SCALES = (0.0, 0.25, 0.5, 1.0, 2.0)
METHODS = ("mse", "hl_gauss", "two_hot")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    quick = quick_mode(args.quick)
    epochs, seeds = (2, (0,)) if quick else (60, (0, 1, 2, 3, 4))
    scales = SCALES[::2] if quick else SCALES
    torch.set_num_threads(1)
    store = RawStore("noisy_targets", quick)
    plan = [(s, sc, m) for s in seeds for sc in scales for m in METHODS]
    todo = [(s, sc, m) for s, sc, m in plan if not store.has(f"{m}_{sc}_{s}")]
    start = time.perf_counter()
    for seed, scale, method in progress(todo, total=len(todo), desc="noisy targets"):
        x, y, xt, yt = dataset(seed)
        gen = torch.Generator().manual_seed(seed)
        y_noisy = y + scale * y.std() * torch.randn(y.shape, generator=gen)
        rec = fit(method, x, y_noisy, xt, yt, seed=seed, epochs=epochs, v_range=support(y))
        rec["noise_scale"] = scale
        store.save(f"{method}_{scale}_{seed}", rec)
    records = store.load_all()
    lines = [
        "# Noisy targets (supervised analogue of paper §5.2.1)",
        "",
        f"Held-out RMSE against clean targets (mean ± s.e.m. over {len(seeds)} seeds), "
        f"make_friedman1, {epochs} epochs. Noise std = scale × std(y).",
        "",
        "| noise scale | " + " | ".join(METHODS) + " |",
        "|---|" + "---|" * len(METHODS),
    ]
    summary: dict[str, dict[str, list[float]]] = {}
    for sc in scales:
        cells = []
        for m in METHODS:
            v = [r["test_rmse"] for r in records if r["method"] == m and r["noise_scale"] == sc]
            mu, se = mean_sem(v)
            summary.setdefault(m, {}).setdefault("mean", []).append(mu)
            summary[m].setdefault("sem", []).append(se)
            cells.append(f"{mu:.3f} ± {se:.3f}")
        lines.append(f"| {sc:g} | " + " | ".join(cells) + " |")
    payload = {
        "script": "benchmarks/noisy_targets.py",
        "command": "python -m benchmarks.noisy_targets",
        "plan": {
            "planned": len(plan),
            "done": sum(store.has(f"{m}_{sc}_{s}") for s, sc, m in plan),
        },
        "config": {
            "epochs": epochs,
            "seeds": list(seeds),
            "scales": list(scales),
            "methods": METHODS,
            "num_bins": 51,
            "sigma_ratio": 0.75,
            "support": "clean range ± 25 %",
            "optimizer": "Adam lr 1e-3 batch 64",
        },
        "environment": environment(),
        "summary": summary,
        "runs": records,
        "wall_s_this_invocation": time.perf_counter() - start,
    }
    stem = write_outputs("noisy_targets", quick, payload, "\n".join(lines) + "\n", store)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for m in METHODS:
        ax.errorbar(
            scales, summary[m]["mean"], yerr=summary[m]["sem"], marker="o", label=m, capsize=3
        )
    ax.set_xlabel("label noise std / std(y)")
    ax.set_ylabel("held-out RMSE (clean targets)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(stem.with_suffix(".png"), dpi=110)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
