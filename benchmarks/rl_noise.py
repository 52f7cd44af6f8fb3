"""Paper §5.2.1 at small scale: does HL-Gauss degrade less than MSE as rewards get noisier?

The agent sees every reward plus zero-mean noise of spread ``eta``,
``Uniform(-eta / 2, eta / 2)`` (the paper's ``Uniform(0, eta)`` less its mean, so that the
noise does not also shift every return off a fixed support; see ``NoisyReward``), ``eta`` in
0, 0.3 and 1.0 (the paper's two largest; its 0.1 is left out to fit the compute budget); the
learning curves are the environment's own returns. HL-Gauss and MSE with the shared recipes
(CartPole: rl-zoo3's DQN settings on ``[0, 100]``; MinAtar: ``minatar_dqn_kwargs(tuned=False)``
on ``[-10, 10]``), 3 seeds, 50k steps; the noiseless MinAtar runs are ``rl_diagnose.py``'s
defaults (the same runs, copied). Reported: each noisy variant's area against the same loss's
noiseless one (the degradation), per game and averaged over games, with 95 % stratified
bootstrap CIs.

Run: ``python -m benchmarks.rl_noise [--quick] [--workers 2]``; resumable like
``rl_diagnose.py`` (``results/rl_noise/raw``).
"""

from __future__ import annotations

from typing import Any

from benchmarks.rl_diagnose import sweep

GAMES = ("CartPole-v1", "MinAtar/SpaceInvaders-v1", "MinAtar/Breakout-v1")
NOISE = (0.0, 0.3, 1.0)
LOSSES = ("mse", "hl_gauss")
VARIANTS: dict[str, tuple[str, str, dict[str, Any]]] = {
    f"{loss}_noise{eta:g}": (
        loss,
        f"reward noise {eta:g}",
        {"recipe": "tuned", "reward_noise": eta},
    )
    for loss in LOSSES
    for eta in NOISE
}
BASELINE = {loss: f"{loss}_noise0" for loss in LOSSES}


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.rl_noise``."""
    sweep(
        "rl_noise",
        VARIANTS,
        BASELINE,
        GAMES,
        "Reward noise (paper §5.2.1) at small scale: HL-Gauss vs MSE",
        argv,
        quick_variants=("hl_gauss_noise0", "hl_gauss_noise1", "mse_noise1"),
        doc=__doc__,
        reuse=("rl_diagnose",),
    )


if __name__ == "__main__":
    main()
