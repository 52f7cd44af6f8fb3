"""Regenerates the figures of the user guide: ``python docs/make_figures.py``."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from hlgauss_torch import C51Loss, HLGaussLoss, TwoHotLoss

OUT = Path(__file__).parent / "_static"


def targets() -> None:
    hl = HLGaussLoss(-5.0, 5.0, 21)
    th = TwoHotLoss(-5.0, 5.0, 21)
    c51 = C51Loss(-5.0, 5.0, 21)
    y = torch.tensor([1.3])
    q = torch.softmax(-((c51.centers - 1.0) ** 2) / 2.0, -1).unsqueeze(0)
    proj = c51.project(q, torch.tensor([0.4]), 0.9, torch.tensor([0.0]))[0]
    fig, axes = plt.subplots(1, 3, figsize=(11, 2.8), sharey=True)
    for ax, (name, centers, p) in zip(
        axes,
        [
            ("Two-Hot (y = 1.3)", th.centers, th.transform_to_probs(y)[0]),
            ("HL-Gauss (y = 1.3, sigma = 0.75 bins)", hl.centers, hl.transform_to_probs(y)[0]),
            ("C51: project 0.4 + 0.9 Z'", c51.centers, proj),
        ],
    ):
        width = float(centers[1] - centers[0]) * 0.9
        ax.bar(centers.numpy(), p.numpy(), width=width, color="tab:blue")
        ax.axvline(1.3 if "C51" not in name else float(proj @ centers), color="k", lw=1, ls="--")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("value")
    axes[0].set_ylabel("target probability")
    fig.tight_layout()
    fig.savefig(OUT / "targets.png", dpi=110)
    plt.close(fig)


def edge_bias() -> None:
    hl = HLGaussLoss(-10.0, 10.0, 51)
    hl_t = HLGaussLoss(-10.0, 10.0, 51, out_of_range="truncate")
    y = torch.linspace(-13.0, 13.0, 1001)
    width = 20.0 / 51
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    for loss, label in ((hl, "clip (default)"), (hl_t, "truncate (paper listing)")):
        err = (loss.transform_from_probs(loss.transform_to_probs(y)) - y.clamp(-10, 10)) / width
        ax.plot(y.numpy(), err.numpy(), label=label)
    ax.axvspan(-10, -10 + 3 * hl.sigma, color="0.9")
    ax.axvspan(10 - 3 * hl.sigma, 10, color="0.9")
    ax.set_xlabel("target y (support [-10, 10], 51 bins)")
    ax.set_ylabel("readout - clip(y), in bins")
    ax.legend(fontsize=8)
    ax.set_title("Readout bias near the ends (shaded: within 3 sigma)", fontsize=10)
    fig.tight_layout()
    fig.savefig(OUT / "edge_bias.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    OUT.mkdir(exist_ok=True)
    targets()
    edge_bias()
    print("wrote", sorted(p.name for p in OUT.glob("*.png")))
