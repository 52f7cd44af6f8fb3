"""Ablations (paper §5.1): sigma / bin width × number of bins, and "representation or loss?".

On the noisy regression task of ``benchmarks/noisy_targets.py`` at noise scale 1 (the cheapest
task here where the losses differ): HL-Gauss with ``sigma / bin_width`` in
{0.25, 0.5, 0.75, 1, 2} × bins in {21, 51, 101, 201}; and, at 51 bins, MSE on a scalar head vs
MSE on the expected value of a softmax head (``mse_categorical``) vs the HL-Gauss cross-entropy
(paper §5.1.1: the gain comes from the loss, not the representation).

Run: ``python -m benchmarks.ablations [--quick]`` (resumable).
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks._common import RawStore, environment, progress, quick_mode, write_outputs
from benchmarks._regression import dataset, fit, mean_sem, support

RATIOS = (0.25, 0.5, 0.75, 1.0, 2.0)
BINS = (21, 51, 101, 201)
NOISE = 1.0
REPRESENTATION = ("mse", "mse_categorical", "hl_gauss")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    quick = quick_mode(args.quick)
    epochs, seeds = (1, (0,)) if quick else (40, (0, 1, 2))
    ratios, bins = ((0.25, 0.75), (21,)) if quick else (RATIOS, BINS)
    torch.set_num_threads(1)
    store = RawStore("ablations", quick)
    jobs = [("hl_gauss", r, b, s) for s in seeds for b in bins for r in ratios]
    jobs += [(m, 0.75, 51, s) for s in seeds for m in REPRESENTATION if m != "hl_gauss"]
    todo = [j for j in jobs if not store.has("_".join(map(str, j)))]
    start = time.perf_counter()
    for method, ratio, nb, seed in progress(todo, total=len(todo), desc="ablations"):
        x, y, xt, yt = dataset(seed)
        gen = torch.Generator().manual_seed(seed)
        y_noisy = y + NOISE * y.std() * torch.randn(y.shape, generator=gen)
        rec = fit(
            method,
            x,
            y_noisy,
            xt,
            yt,
            seed=seed,
            epochs=epochs,
            v_range=support(y),
            num_bins=nb,
            sigma_ratio=ratio,
        )
        rec.update(sigma_ratio=ratio, num_bins=nb)
        store.save("_".join(map(str, (method, ratio, nb, seed))), rec)
    recs = store.load_all()

    def cell(method: str, ratio: float, nb: int) -> tuple[float, float]:
        return mean_sem(
            [
                r["test_rmse"]
                for r in recs
                if r["method"] == method and r["sigma_ratio"] == ratio and r["num_bins"] == nb
            ]
        )

    lines = [
        "# Ablations (paper §5.1)",
        "",
        f"Held-out RMSE (mean ± s.e.m. over {len(seeds)} seeds), make_friedman1 with label "
        f"noise 1 × std(y), {epochs} epochs.",
        "",
        "## HL-Gauss: sigma / bin width × bins",
        "",
        "| bins | " + " | ".join(f"σ/w = {r:g}" for r in ratios) + " |",
        "|---|" + "---|" * len(ratios),
    ]
    grid = []
    for nb in bins:
        row = [cell("hl_gauss", r, nb) for r in ratios]
        grid.append([m for m, _ in row])
        lines.append(f"| {nb} | " + " | ".join(f"{m:.3f} ± {e:.3f}" for m, e in row) + " |")
    lines += ["", "## Representation or loss? (51 bins)", "", "| method | RMSE |", "|---|---|"]
    rep = {}
    for m in REPRESENTATION:
        rep[m] = (
            cell(m, 0.75, 51 if 51 in bins else bins[0]) if m == "hl_gauss" else cell(m, 0.75, 51)
        )
        lines.append(f"| {m} | {rep[m][0]:.3f} ± {rep[m][1]:.3f} |")
    payload = {
        "script": "benchmarks/ablations.py",
        "command": "python -m benchmarks.ablations",
        "plan": {"planned": len(jobs), "done": sum(store.has("_".join(map(str, j))) for j in jobs)},
        "config": {
            "epochs": epochs,
            "seeds": list(seeds),
            "ratios": list(ratios),
            "bins": list(bins),
            "noise_scale": NOISE,
        },
        "environment": environment(),
        "grid_rmse": grid,
        "representation": rep,
        "runs": recs,
        "wall_s_this_invocation": time.perf_counter() - start,
    }
    stem = write_outputs("ablations", quick, payload, "\n".join(lines) + "\n", store)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for nb, means in zip(bins, grid):
        ax.plot(ratios, means, marker="o", label=f"{nb} bins")
    ax.set_xscale("log")
    ax.set_xticks(list(ratios), [f"{r:g}" for r in ratios])
    ax.minorticks_off()
    ax.set_xlabel("sigma / bin width")
    ax.set_ylabel("held-out RMSE")
    ax.axhline(rep["mse"][0], color="k", ls="--", lw=1, label="MSE (scalar head)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(stem.with_suffix(".png"), dpi=110)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
