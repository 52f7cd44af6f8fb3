"""Value-based RL with classification losses (paper §4.1), at small scale on 2 CPU cores.

``HLGaussDQN`` with ``loss`` in mse, huber, hl_gauss, two_hot and c51 — the same network body,
optimiser, replay and exploration for every loss — on CartPole-v1 and four MinAtar games
(Breakout, Asterix, Freeway, SpaceInvaders), 5 seeds each. Every training episode is logged.
Reported: per-game learning curves, the area under the learning curve over environment steps
(the mean over 5k-step windows of the mean return of the training episodes ending in each),
the final greedy return (10 evaluation episodes), and per benchmark family (MinAtar's four
games together, CartPole on its own) the interquartile mean of min-max normalised scores (0 =
a random policy, 1 = the best run of any loss on that game) with 95 % stratified bootstrap
confidence intervals (10,000 replicates), and the probability of improvement of HL-Gauss
over each other loss (Agarwal et al. 2021).

Hyper-parameters (the same for every loss): CartPole uses rl-zoo3's tuned DQN settings;
MinAtar uses the paper's Appendix B values where they apply (Adam, batch 32, update every 4
steps, 51 bins on [-10, 10] for MinAtar's small rewards, sigma / bin width 0.75, n-step 1,
gamma 0.99) with a budget-scaled schedule (see ``MINATAR``). Budgets are far below the paper's
(200M Atari frames): ``--quick`` runs a smoke test in about a minute; the full mode took 3.2
worker-hours (about 1.6 h on 2 cores). Two single-thread worker processes run in parallel.

Run: ``python -m benchmarks.rl_compare [--quick] [--workers 2]``. Resumable: each finished
(game, loss, seed) run is saved under ``results/rl_compare/raw`` and skipped next time.
"""

from __future__ import annotations

import argparse
import time
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from benchmarks._common import (
    RawStore,
    environment,
    quick_mode,
    run_pool,
    window_curve,
    write_outputs,
)
from benchmarks.stats import iqm, probability_of_improvement, stratified_bootstrap_ci
from hlgauss_torch.sb3 import cartpole_dqn_kwargs, minatar_dqn_kwargs

if TYPE_CHECKING:
    from hlgauss_torch.sb3.dqn import DQNLoss

LOSSES = ("mse", "huber", "hl_gauss", "two_hot", "c51")
GAMES = (
    "CartPole-v1",
    "MinAtar/Breakout-v1",
    "MinAtar/Asterix-v1",
    "MinAtar/Freeway-v1",
    "MinAtar/SpaceInvaders-v1",
)

# the schedule and support every loss shares (the loss is chosen per run)
CARTPOLE: dict[str, Any] = dict(policy="MlpPolicy", **cartpole_dqn_kwargs(tuned=False))
MINATAR: dict[str, Any] = dict(policy="CnnPolicy", **minatar_dqn_kwargs(tuned=False))
del CARTPOLE["loss"], MINATAR["loss"]
FULL_STEPS = {"CartPole-v1": 50_000, "MinAtar": 50_000}
QUICK_STEPS = {"CartPole-v1": 1_500, "MinAtar": 1_500}


def config(game: str, quick: bool) -> tuple[dict[str, Any], int]:
    cfg = dict(CARTPOLE if game.startswith("CartPole") else MINATAR)
    steps = (QUICK_STEPS if quick else FULL_STEPS)[
        "CartPole-v1" if "CartPole" in game else "MinAtar"
    ]
    if quick:
        cfg.update(
            learning_starts=200,
            train_freq=16 if "CartPole" in game else 4,
            gradient_steps=8 if "CartPole" in game else 1,
            target_update_interval=100,
        )
    return cfg, steps


def make_env(game: str) -> Any:
    import gymnasium as gym

    from hlgauss_torch.sb3.common import maybe_register_minatar

    maybe_register_minatar(game)
    return gym.make(game)


def random_score(game: str, episodes: int, seed: int = 0) -> float:
    env = make_env(game)
    env.action_space.seed(seed)
    total = []
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        done, ret = False, 0.0
        while not done:
            _, r, term, trunc, _ = env.step(env.action_space.sample())
            ret += float(r)
            done = term or trunc
        total.append(ret)
    return float(np.mean(total))


def run_one(job: tuple[str, str, int, bool]) -> tuple[str, dict[str, Any]]:
    game, loss, seed, quick = job
    import torch
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    from hlgauss_torch.sb3 import HLGaussDQN

    torch.set_num_threads(1)
    cfg, steps = config(game, quick)
    policy = cfg.pop("policy")
    env = Monitor(make_env(game))
    model = HLGaussDQN(policy, env, loss=cast("DQNLoss", loss), seed=seed, **cfg)
    start = time.perf_counter()
    model.learn(steps)
    wall = time.perf_counter() - start
    eval_env = Monitor(make_env(game))
    eval_env.reset(seed=100_000 + seed)
    mean, std = cast(
        "tuple[float, float]",
        evaluate_policy(model, eval_env, n_eval_episodes=3 if quick else 10, deterministic=True),
    )
    returns = [float(r) for r in env.get_episode_rewards()]
    ends = np.cumsum(env.get_episode_lengths()).tolist()
    record = dict(
        game=game,
        loss=loss,
        seed=seed,
        steps=steps,
        final_return=float(mean),
        final_std=float(std),
        auc=area(returns, ends, steps),
        episode_returns=returns,
        episode_end_steps=ends,
        wall_s=wall,
        hyperparameters={k: str(v) for k, v in cfg.items()},
    )
    return f"{game.replace('/', '_')}__{loss}__{seed}", record


def area(returns: list[float], ends: list[int], steps: int) -> float:
    """Area under the learning curve over environment steps: the mean over ``WINDOW``-step
    windows of the mean return of the episodes ending in each (``_common.window_curve``),
    so the many short episodes of early exploration weigh no more than the later ones."""

    return float(window_curve(returns, ends, steps, WINDOW if steps >= 10 * WINDOW else 500).mean())


FAMILIES = {"CartPole": ("CartPole-v1",), "MinAtar": tuple(g for g in GAMES if "MinAtar" in g)}
WINDOW = 5_000
BOOTSTRAP_REPS = 10_000


def summarise(
    records: list[dict[str, Any]],
    games: tuple[str, ...],
    randoms: dict[str, float],
    seeds: int,
    reps: int = BOOTSTRAP_REPS,
) -> tuple[dict[str, Any], str]:
    lines = ["# Value-based RL: DQN with classification losses (paper §4.1, small scale)", ""]
    per_game: dict[str, dict[str, dict[str, float]]] = {}
    for metric, title in (
        ("auc", f"Area under the learning curve (mean return over {WINDOW}-step windows)"),
        ("final_return", "Final greedy return (10 episodes)"),
    ):
        lines += [
            f"## {title}",
            "",
            "| game | " + " | ".join(LOSSES) + " |",
            "|---|" + "---|" * len(LOSSES),
        ]
        for g in games:
            cells = []
            for lo in LOSSES:
                v = np.array([r[metric] for r in records if r["game"] == g and r["loss"] == lo])
                if v.size == 0:
                    cells.append("—")
                    continue
                sem = v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else 0.0
                per_game.setdefault(g, {}).setdefault(lo, {})[metric] = float(v.mean())
                cells.append(f"{v.mean():.1f} ± {sem:.1f} (n={v.size})")
            lines.append(f"| {g} | " + " | ".join(cells) + " |")
        lines.append("")
    agg: dict[str, Any] = {"random_scores": randoms}
    for family, members in FAMILIES.items():
        fam = tuple(g for g in members if g in games)
        block, text = family_aggregate(records, fam, randoms, seeds, reps, family)
        agg[family] = block
        lines += text
    return {"per_game": per_game, "aggregate": agg}, "\n".join(lines) + "\n"


def family_aggregate(
    records: list[dict[str, Any]],
    games: tuple[str, ...],
    randoms: dict[str, float],
    seeds: int,
    reps: int,
    family: str,
    losses: tuple[str, ...] = LOSSES,
    metrics: tuple[tuple[str, str, str], ...] = (
        ("final_return", "final", "final return"),
        ("auc", "auc", "AUC"),
    ),
    against: str = "hl_gauss",
    key: str = "loss",
) -> tuple[dict[str, Any], list[str]]:
    """IQM and probability of improvement over one benchmark family's games.

    Each run's ``metrics`` (record field, key in the output, name in the table) are min-max
    normalised per game: 0 = the random policy's return, 1 = the best run of any of ``losses``
    on that game. Games where some loss has fewer than ``seeds`` runs are left out. ``key`` is
    the record field that names the loss (a sweep's ``variant``); ``against`` is compared with
    every other loss.
    """
    lines: list[str] = []
    complete = [
        g
        for g in games
        if all(sum(1 for r in records if r["game"] == g and r[key] == lo) == seeds for lo in losses)
    ]
    agg: dict[str, Any] = {"games": complete}
    if not complete:
        return agg, lines
    ours = [r for r in records if r["game"] in complete and r[key] in losses]

    def scores(lo: str, metric: str) -> np.ndarray:
        cols = []
        for g in complete:
            v = sorted((r["seed"], r[metric]) for r in ours if r["game"] == g and r[key] == lo)
            hi = max(r[metric] for r in ours if r["game"] == g)
            cols.append([(x - randoms[g]) / max(hi - randoms[g], 1e-8) for _, x in v])
        return np.array(cols).T

    names = [m[2] for m in metrics]
    lines += [
        f"## Aggregate: {family}",
        "",
        f"Min-max normalised (0 = random policy, 1 = best run on the game), "
        f"{len(complete)} games × {seeds} seeds; IQM with 95 % stratified bootstrap CI.",
        "",
        "| loss | " + " | ".join(f"IQM {n}" for n in names) + " |",
        "|---|" + "---|" * len(metrics),
    ]
    fmt = "{0:.3f} [{1:.3f}, {2:.3f}]"
    for lo in losses:
        ests = [stratified_bootstrap_ci(iqm, scores(lo, m), reps=reps) for m, _, _ in metrics]
        agg[lo] = {f"iqm_{k}": e for (_, k, _), e in zip(metrics, ests)}
        lines.append(f"| {lo} | " + " | ".join(fmt.format(*e) for e in ests) + " |")
    lines += [
        "",
        "| comparison | " + " | ".join(f"P(X > Y), {n}" for n in names) + " |",
        "|---|" + "---|" * len(metrics),
    ]
    for y in losses:
        if y == against:
            continue
        ests = [
            stratified_bootstrap_ci(
                probability_of_improvement, scores(against, m), scores(y, m), reps=reps
            )
            for m, _, _ in metrics
        ]
        agg[f"poi_{against}_vs_{y}"] = {k: e for (_, k, _), e in zip(metrics, ests)}
        cells = " | ".join(f"{e[0]:.2f} [{e[1]:.2f}, {e[2]:.2f}]" for e in ests)
        lines.append(f"| {against} > {y} | {cells} |")
    lines.append("")
    return agg, lines


def plot(records: list[dict[str, Any]], games: tuple[str, ...], path: Any) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(games), figsize=(3.6 * len(games), 3.0), squeeze=False)
    for ax, g in zip(axes[0], games):
        for lo in LOSSES:
            runs = [r for r in records if r["game"] == g and r["loss"] == lo]
            if not runs:
                continue
            grid = np.linspace(0, runs[0]["steps"], 50)
            curves = []
            for r in runs:
                if not r["episode_returns"]:
                    continue
                ret = np.asarray(r["episode_returns"])
                k = max(1, min(20, ret.size // 10))
                smooth = np.convolve(ret, np.ones(k) / k, mode="valid")  # trailing average
                curves.append(np.interp(grid, r["episode_end_steps"][k - 1 :], smooth))
            if curves:
                ax.plot(grid, np.mean(curves, 0), label=lo)
        ax.set_title(g.replace("MinAtar/", ""), fontsize=10)
        ax.set_xlabel("env steps")
    axes[0][0].set_ylabel("training episode return")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument(
        "--no-train",
        action="store_true",
        help="only summarise the runs already saved for the first --seeds seeds",
    )
    args = ap.parse_args(argv)
    quick = quick_mode(args.quick)
    games = GAMES[:2] if quick else GAMES
    seeds = args.seeds or (1 if quick else 5)
    store = RawStore("rl_compare", quick)
    # seed-major order: an interrupted run still has every loss for the first seeds
    jobs = [(g, lo, s, quick) for s in range(seeds) for g in games for lo in LOSSES]
    todo = [j for j in jobs if not store.has(f"{j[0].replace('/', '_')}__{j[1]}__{j[2]}")]
    if args.no_train:
        todo = []
    start = time.perf_counter()
    run_pool(store, run_one, todo, args.workers, "rl runs")
    # the area is recomputed from the logged episodes, so runs saved before it was taken over
    # environment steps are reported the same way as new ones
    records = [
        r | {"auc": area(r["episode_returns"], r["episode_end_steps"], r["steps"])}
        for r in store.load_all()
        if r["seed"] < seeds
    ]
    randoms = {g: random_score(g, 3 if quick else 20) for g in games}
    summary, table = summarise(records, games, randoms, seeds, 200 if quick else BOOTSTRAP_REPS)
    cfgs = {
        g: {k: str(v) for k, v in config(g, quick)[0].items()} | {"steps": config(g, quick)[1]}
        for g in games
    }
    full_seeds = 1 if quick else 5
    plan = [(g, lo, s) for s in range(full_seeds) for g in games for lo in LOSSES]
    command = "python -m benchmarks.rl_compare --no-train"
    payload = {
        "script": "benchmarks/rl_compare.py",
        "command": command,
        "plan": {
            "planned": len(plan),
            "done": sum(store.has(f"{g.replace('/', '_')}__{lo}__{s}") for g, lo, s in plan),
        },
        "config": {"games": games, "losses": LOSSES, "seeds": seeds, "per_game": cfgs},
        "environment": environment(),
        "summary": summary,
        "runs": records,
        "wall_s_this_invocation": time.perf_counter() - start,
    }
    stem = write_outputs(
        "rl_compare", quick, payload, table, store, complete=seeds == full_seeds, command=command
    )
    plot(records, games, stem.with_suffix(".png"))
    print(table)


if __name__ == "__main__":
    main()
