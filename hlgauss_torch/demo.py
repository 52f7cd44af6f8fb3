"""Demo: HL-Gauss DQN against MSE DQN on CartPole-v1, side by side.

Run ``python -m hlgauss_torch.demo`` (needs the ``sb3`` and ``examples`` extras). It trains
:class:`hlgauss_torch.sb3.HLGaussDQN` twice on the same seeds, with the HL-Gauss cross-entropy and
with the plain mean squared TD error (SB3's DQN with the squared error in place of the Huber
loss; the same MLP body and rl-zoo3's CartPole hyper-parameters), prints a comparison table and
saves a plot of the learning curves.

``HLGAUSS_QUICK=1`` shrinks it to a smoke test of a few seconds.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from hlgauss_torch.sb3.dqn import DQNLoss

QUICK = os.environ.get("HLGAUSS_QUICK", "") not in ("", "0")

LOSSES: dict[DQNLoss, str] = {"hl_gauss": "HL-Gauss (cross-entropy)", "mse": "MSE (regression)"}


def _run(loss: DQNLoss, steps: int, seed: int, progress: bool) -> dict[str, Any]:
    import gymnasium as gym
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    from hlgauss_torch.sb3 import HLGaussDQN, cartpole_dqn_kwargs

    env = Monitor(gym.make("CartPole-v1"))
    kwargs = cartpole_dqn_kwargs(loss)  # the recipe: rl-zoo3's schedule, support (0, 100)
    if QUICK:
        kwargs.update(learning_starts=100, train_freq=16, gradient_steps=8)
    model = HLGaussDQN("MlpPolicy", env, seed=seed, **kwargs)
    start = time.perf_counter()
    model.learn(steps, progress_bar=progress)
    wall = time.perf_counter() - start
    eval_env = Monitor(gym.make("CartPole-v1"))
    eval_env.reset(seed=10_000 + seed)
    mean, std = evaluate_policy(model, eval_env, n_eval_episodes=3 if QUICK else 10)
    assert isinstance(mean, float) and isinstance(std, float)
    returns = np.asarray(env.get_episode_rewards(), dtype=float)
    lengths = np.cumsum(env.get_episode_lengths())
    return dict(
        loss=loss,
        seed=seed,
        eval_mean=float(mean),
        eval_std=float(std),
        train_mean=float(returns.mean()) if returns.size else float("nan"),
        returns=returns.tolist(),
        steps=lengths.tolist(),
        wall_s=wall,
    )


def _plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for loss, label in LOSSES.items():
        for i, r in enumerate(x for x in results if x["loss"] == loss):
            ret = np.asarray(r["returns"])
            if ret.size == 0:
                continue
            k = max(1, min(10, ret.size // 5))
            smooth = np.convolve(ret, np.ones(k) / k, mode="valid")
            color = "tab:blue" if loss == "hl_gauss" else "tab:orange"
            ax.plot(
                r["steps"][k - 1 :], smooth, color=color, alpha=0.8, label=label if i == 0 else None
            )
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return (moving average)")
    ax.set_title("DQN on CartPole-v1: HL-Gauss vs MSE")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    """Runs the demo; returns the per-run results (also printed as a table)."""
    parser = argparse.ArgumentParser(
        prog="python -m hlgauss_torch.demo",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--steps", type=int, default=2_000 if QUICK else 50_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="e.g. --seeds 0 1 2")
    parser.add_argument("--plot", type=Path, default=Path("hlgauss_demo.png"))
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    args = parser.parse_args(argv)
    try:
        import stable_baselines3  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise SystemExit(
            'The demo needs the extras: pip install "hlgauss-torch[sb3,examples]"'
        ) from e

    results = []
    for seed in args.seeds:
        for loss, label in LOSSES.items():
            print(f"training {label}, seed {seed}, {args.steps} steps")
            results.append(_run(loss, args.steps, seed, progress=not args.no_progress))

    print()
    print("| loss | seeds | greedy eval return | mean training-episode return | wall s |")
    print("|---|---|---|---|---|")
    for loss, label in LOSSES.items():
        rs = [r for r in results if r["loss"] == loss]
        ev = np.array([r["eval_mean"] for r in rs])
        tr = np.array([r["train_mean"] for r in rs])
        wall = np.array([r["wall_s"] for r in rs])
        print(
            f"| {label} | {len(rs)} | {ev.mean():.1f} (per seed: "
            f"{', '.join(f'{v:.0f}' for v in ev)}) | {tr.mean():.1f} | {wall.mean():.0f} |"
        )
    _plot(results, args.plot)
    print(f"\nlearning curves saved to {args.plot}")
    print(
        "The mean training-episode return is the area under the learning curve: it separates"
        " the losses at this budget better than the final greedy return, which saturates at 500."
    )
    n = len(args.seeds)
    print(
        f"This ran {n} seed{'s' if n != 1 else ''} per loss: seeds differ a lot on CartPole, so"
        " one seed is an anecdote. benchmarks/results/rl_compare.md has 5 seeds per loss, with"
        " confidence intervals."
    )
    return results


if __name__ == "__main__":
    main()
