"""The paper's headline at small scale: does HL-Gauss gain more from a bigger network?

MinAtar's CNN (one 3x3 convolution of 16 channels, a 128-unit layer) at 1x and 4x width (64
channels, 512 units: about 16x the parameters), HL-Gauss and MSE with ``minatar_dqn_kwargs()``
on SpaceInvaders and Breakout, 3 seeds, 50k steps; the 1x runs are ``rl_diagnose.py``'s
defaults (the same runs, copied). Reported: the 4x network's area against the
same loss's 1x, per game and averaged, with 95 % stratified bootstrap CIs, and each loss
against MSE at the same width.

Run: ``python -m benchmarks.rl_scale [--quick] [--workers 2]``; resumable like
``rl_diagnose.py`` (``results/rl_scale/raw``).
"""

from __future__ import annotations

from typing import Any

from benchmarks.rl_diagnose import sweep

GAMES = ("MinAtar/SpaceInvaders-v1", "MinAtar/Breakout-v1")
WIDTHS = (1, 4)
LOSSES = ("mse", "hl_gauss")
VARIANTS: dict[str, tuple[str, str, dict[str, Any]]] = {
    f"{loss}_w{w}": (loss, f"CNN width {w}x", {"recipe": "tuned", "cnn_width": w})
    for loss in LOSSES
    for w in WIDTHS
}
BASELINE = {loss: f"{loss}_w1" for loss in LOSSES}


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.rl_scale``."""
    sweep(
        "rl_scale",
        VARIANTS,
        BASELINE,
        GAMES,
        "Network width at small scale: HL-Gauss vs MSE (MinAtar CNN, 1x and 4x)",
        argv,
        quick_variants=("hl_gauss_w1", "hl_gauss_w4"),
        doc=__doc__,
        reuse=("rl_diagnose",),
    )


if __name__ == "__main__":
    main()
