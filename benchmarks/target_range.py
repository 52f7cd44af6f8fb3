"""Do the RL comparison's TD targets leave the support? A diagnostic for ``rl_compare.py``.

Trains ``HLGaussDQN`` with the RL comparison's exact configuration (``rl_compare.config``) and,
every fifth of the budget, measures the TD targets ``r + gamma (1 - done) max_a Q_target(s', a)``
on 10 replay batches of 1024: the fraction outside ``[v_min, v_max]`` (what the categorical
losses clip), their maximum and mean, and the mean return of the last 20 training episodes.
Default: MinAtar SpaceInvaders (where HL-Gauss and Two-Hot plateaued below the scalar losses),
HL-Gauss and MSE, seed 0, 50k steps: about 3 minutes here.

Run: ``python -m benchmarks.target_range [--quick] [--game G] [--losses hl_gauss mse]
[--seeds 1]``; writes ``results/target_range.{json,md}``.
"""

from __future__ import annotations

import argparse
import time
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from benchmarks._common import environment, quick_mode, write_outputs
from benchmarks.rl_compare import config, make_env

if TYPE_CHECKING:
    from hlgauss_torch.sb3.dqn import DQNLoss

CHECKPOINTS = 5
BATCHES, BATCH_SIZE = 10, 1024


def td_targets(model: Any) -> Any:
    """TD targets of ``BATCHES`` replay batches as one tensor (the maximum over actions)."""
    import torch

    out = []
    with torch.no_grad():
        for _ in range(BATCHES):
            data = model.replay_buffer.sample(BATCH_SIZE)
            next_q = model.q_net_target(data.next_observations)  # expected Q, (B, A)
            next_value = next_q.max(dim=1, keepdim=True).values
            out.append(data.rewards + (1.0 - data.dones) * model.gamma * next_value)
    return torch.cat(out)


def run_one(game: str, loss: str, seed: int, quick: bool) -> dict[str, Any]:
    """Trains one agent in a single ``learn()`` call, measuring at every fifth of the budget.

    One call keeps SB3's exploration schedule and learning-rate progress those of the RL
    comparison's runs (training in chunks would restart them on each chunk's remaining steps).
    """
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor

    from hlgauss_torch.sb3 import HLGaussDQN

    torch.set_num_threads(1)
    cfg, steps = config(game, quick)
    policy = cfg.pop("policy")
    env = Monitor(make_env(game))
    model = HLGaussDQN(policy, env, loss=cast("DQNLoss", loss), seed=seed, **cfg)
    points: list[dict[str, Any]] = []
    every = steps // CHECKPOINTS

    class Measure(BaseCallback):
        def _on_step(self) -> bool:
            buffer = model.replay_buffer
            if self.num_timesteps % every == 0 and buffer is not None and buffer.size() > 0:
                # the measurement's replay samples must not shift the training's own
                state = np.random.get_state()
                t = td_targets(model)
                np.random.set_state(state)
                outside = (t > model.v_max) | (t < model.v_min)
                recent = env.get_episode_rewards()[-20:]
                points.append(
                    dict(
                        steps=int(self.num_timesteps),
                        exploration_rate=float(model.exploration_rate),
                        target_out_of_support=float(outside.float().mean()),
                        target_max=float(t.max()),
                        target_mean=float(t.mean()),
                        recent_return=float(np.mean(recent)) if recent else 0.0,
                    )
                )
            return True

    start = time.perf_counter()
    model.learn(steps, callback=Measure())
    return dict(
        game=game,
        loss=loss,
        seed=seed,
        support=[model.v_min, model.v_max],
        checkpoints=points,
        wall_s=time.perf_counter() - start,
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--game", default="MinAtar/SpaceInvaders-v1")
    ap.add_argument("--losses", nargs="+", default=["hl_gauss", "mse"])
    ap.add_argument("--seeds", type=int, default=1)
    args = ap.parse_args(argv)
    quick = quick_mode(args.quick)
    runs = [
        run_one(args.game, loss, seed, quick) for seed in range(args.seeds) for loss in args.losses
    ]
    lines = [
        "# TD targets vs the support (diagnostic for the RL comparison)",
        "",
        f"{args.game}, the RL comparison's configuration; TD targets on "
        f"{BATCHES} x {BATCH_SIZE} replay samples at each checkpoint.",
        "",
        "| loss | seed | steps | epsilon | outside support | max target | mean target "
        "| recent return |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for run in runs:
        for p in run["checkpoints"]:
            lines.append(
                f"| {run['loss']} | {run['seed']} | {p['steps']} | {p['exploration_rate']:.3f} | "
                f"{p['target_out_of_support']:.4f} | {p['target_max']:.2f} | "
                f"{p['target_mean']:.2f} | {p['recent_return']:.1f} |"
            )
    payload = {
        "config": {"game": args.game, "losses": args.losses, "seeds": args.seeds},
        "environment": environment(),
        "summary": {
            f"{r['loss']}/{r['seed']}": max(p["target_out_of_support"] for p in r["checkpoints"])
            for r in runs
        },
        "runs": runs,
    }
    write_outputs("target_range", quick, payload, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
