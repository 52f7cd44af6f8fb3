"""Training throughput: SB3 ``DQN`` vs ``HLGaussDQN``.

Environment steps per second of ``model.learn`` for SB3's own ``DQN`` (Huber loss, scalar
head) and for ``HLGaussDQN`` with each loss, alternating candidates in shuffled order within
each round, the same seed for every candidate, one thread. Reported: the median over rounds
of the per-round ratio to SB3 ``DQN`` (higher is faster), main-thread CPU time beside wall
time. Each candidate runs with its own defaults: SB3's ``DQN`` uses Adam's for-loop
implementation, ``HLGaussDQN`` PyTorch's fused Adam (the same update up to float rounding;
Adam's per-parameter loops are a large part of a small network's update, and the categorical
head has more parameters). Two like-for-like pairs separate that default from the head's cost:
``sb3_dqn_fused`` (SB3 given ``optimizer_kwargs=dict(fused=True)``) against ``hl_gauss``, and
``hl_gauss_loop`` (``fused=False``, SB3's Adam) against ``sb3_dqn``. CartPole-v1 uses rl-zoo3's
hyper-parameters (128 gradient steps every 256 env steps);
MinAtar Breakout trains every 4 steps with batch 32. Timings on a shared machine are noisy:
compare ratios from the same run only. Nothing here is a pass/fail test.

Run: ``python -m benchmarks.dqn_throughput [--quick] [--rounds 5] [--steps 6000]``; writes
``results/dqn_throughput.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import torch

from benchmarks._common import environment, quick_mode, write_outputs
from hlgauss_torch.sb3 import cartpole_dqn_kwargs, minatar_dqn_kwargs

if TYPE_CHECKING:
    from hlgauss_torch.sb3.dqn import DQNLoss

CANDIDATES = ("sb3_dqn", "hl_gauss", "two_hot", "c51", "mse", "sb3_dqn_fused", "hl_gauss_loop")
#: (candidate, baseline) pairs that use the same Adam implementation
LIKE_FOR_LIKE = (("hl_gauss", "sb3_dqn_fused"), ("hl_gauss_loop", "sb3_dqn"))
# the schedule every loss shares; the loss and support (which SB3's DQN does not take) apart
_RECIPES = {
    "CartPole-v1": cartpole_dqn_kwargs(tuned=False),
    "MinAtar/Breakout-v1": minatar_dqn_kwargs(tuned=False) | dict(learning_starts=1000),
}
_OURS = ("loss", "v_min", "v_max", "num_bins")
ENVS: dict[str, dict[str, Any]] = {
    env: dict(
        policy="MlpPolicy" if env.startswith("CartPole") else "CnnPolicy",
        **{k: v for k, v in recipe.items() if k not in _OURS},
    )
    for env, recipe in _RECIPES.items()
}
SUPPORT = {env: (recipe["v_min"], recipe["v_max"]) for env, recipe in _RECIPES.items()}


def build(candidate: str, env_id: str, seed: int) -> Any:
    from stable_baselines3 import DQN

    from hlgauss_torch.sb3 import HLGaussDQN, MinAtarCNN
    from hlgauss_torch.sb3.common import maybe_register_minatar

    maybe_register_minatar(env_id)
    cfg = dict(ENVS[env_id])
    policy = cfg.pop("policy")
    policy_kwargs = dict(cfg.pop("policy_kwargs", {}))
    loss = candidate.removesuffix("_fused").removesuffix("_loop")
    if candidate != loss:  # an explicit Adam implementation, else each library's default
        policy_kwargs["optimizer_kwargs"] = dict(fused=candidate.endswith("_fused"))
    if loss == "sb3_dqn":
        if env_id.startswith("MinAtar"):  # SB3's NatureCNN cannot take 10x10 boolean images
            policy_kwargs.update(features_extractor_class=MinAtarCNN, net_arch=[])
        return DQN(policy, env_id, seed=seed, policy_kwargs=policy_kwargs, **cfg)
    v_min, v_max = SUPPORT[env_id]
    return HLGaussDQN(
        policy,
        env_id,
        loss=cast("DQNLoss", loss),
        v_min=v_min,
        v_max=v_max,
        num_bins=51,
        seed=seed,
        policy_kwargs=policy_kwargs,
        **cfg,
    )


def render(payload: dict[str, Any]) -> str:
    """The Markdown report of a run; also adds its ``summary`` (ratios) to ``payload``."""
    rows, rounds, steps = payload["runs"], payload["config"]["rounds"], payload["config"]["steps"]
    pairs = tuple(f"{c} / {b}" for c, b in LIKE_FOR_LIKE)
    lines = [
        "# DQN training throughput",
        "",
        f"Env steps per second of `learn({steps})`, {rounds} alternating rounds, 1 thread; "
        "median of per-round ratios to SB3 `DQN` (wall; CPU time in parentheses). "
        "Higher is faster.",
        "",
        "| env | SB3 DQN steps/s | " + " | ".join(CANDIDATES[1:] + pairs) + " |",
        "|---|---:|" + "---:|" * (len(CANDIDATES) - 1 + len(pairs)),
    ]
    spread = [
        "",
        "Spread over rounds: lowest - highest per-round wall ratio (the machine is shared; a "
        "wide spread means the medians above are uncertain by about as much).",
        "",
        "| env | " + " | ".join(CANDIDATES[1:] + pairs) + " |",
        "|---|" + "---:|" * (len(CANDIDATES) - 1 + len(pairs)),
    ]
    summary: dict[str, Any] = {}
    # (candidate, baseline, summary key): every candidate against SB3's defaults, then the
    # pairs that use the same Adam implementation
    comparisons = [(c, "sb3_dqn", c) for c in CANDIDATES[1:]]
    comparisons += [(c, b, f"{c}_vs_{b}") for c, b in LIKE_FOR_LIKE]
    for env_id in payload["config"]["envs"]:
        by_cand: dict[str, dict[int, dict[str, Any]]] = {}
        for r in rows:
            if r["env"] == env_id:
                by_cand.setdefault(r["candidate"], {})[r["round"]] = r
        cells, ranges = [], []
        for cand, baseline, key in comparisons:
            mine, base = by_cand[cand], by_cand[baseline]
            walls = [base[k]["wall_s"] / r["wall_s"] for k, r in mine.items()]
            wall = statistics.median(walls)
            cpu = statistics.median(base[k]["cpu_s"] / r["cpu_s"] for k, r in mine.items())
            summary.setdefault(env_id, {})[key] = {
                "ratio_wall": wall,
                "ratio_cpu": cpu,
                "ratio_wall_min": min(walls),
                "ratio_wall_max": max(walls),
            }
            cells.append(f"{wall:.2f} ({cpu:.2f})")
            ranges.append(f"{min(walls):.2f} - {max(walls):.2f}")
        sps = statistics.median(r["steps_per_s"] for r in by_cand["sb3_dqn"].values())
        lines.append(f"| {env_id} | {sps:.0f} | " + " | ".join(cells) + " |")
        spread.append(f"| {env_id} | " + " | ".join(ranges) + " |")
    payload["summary"] = summary
    return "\n".join(lines + spread) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rounds", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument(
        "--render", metavar="JSON", default=None, help="rewrite the report of a saved run"
    )
    args = ap.parse_args(argv)
    if args.render:
        saved = json.loads(Path(args.render).read_text())
        text = render(saved)
        Path(args.render).with_suffix(".md").write_text(text)
        Path(args.render).write_text(json.dumps(saved, indent=1))
        print(text)
        return
    quick = quick_mode(args.quick)
    rounds = args.rounds or (1 if quick else 5)
    steps = args.steps or (1_300 if quick else 6_000)
    torch.set_num_threads(1)
    rng = random.Random(0)
    rows: list[dict[str, Any]] = []
    for env_id in ENVS:
        for rnd in range(rounds):
            order = list(CANDIDATES)
            rng.shuffle(order)
            for cand in order:
                model = build(cand, env_id, seed=rnd)
                w0, c0 = time.perf_counter(), time.thread_time()
                model.learn(steps)
                wall, cpu = time.perf_counter() - w0, time.thread_time() - c0
                rows.append(
                    dict(
                        env=env_id,
                        round=rnd,
                        candidate=cand,
                        steps=steps,
                        wall_s=wall,
                        cpu_s=cpu,
                        steps_per_s=steps / wall,
                    )
                )
                print(f"{env_id} round {rnd} {cand:13s} {steps / wall:7.0f} steps/s")
    payload = {
        "config": {"rounds": rounds, "steps": steps, "envs": ENVS, "support": SUPPORT},
        "environment": environment(),
        "runs": rows,
    }
    text = render(payload)
    write_outputs("dqn_throughput", quick, payload, text)
    print(text)


if __name__ == "__main__":
    main()
