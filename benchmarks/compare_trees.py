"""Speed of two source trees of hlgauss-torch side by side: did a change make anything slower?

Each *probe* runs in a fresh process whose ``sys.path`` starts with one tree, so that tree's
``hlgauss_torch`` (and its native kernels, if built there) is the one imported:

- ``loss``: forward + backward of ``HLGaussLoss`` and ``TwoHotLoss`` (float32, one thread) at a
  DQN batch (32 x 51), a larger batch (256 x 51) and a supervised one (4096 x 101); the median
  over 7 blocks of the per-call time;
- ``dqn``: wall time of 4,000 ``HLGaussDQN`` steps on MinAtar Breakout (one update every 4
  steps, after 1,000 warm-up steps), for HL-Gauss and for MSE.

The trees alternate, ``old new old new ...``, ``--pairs`` times, and each figure's ratio
new / old is taken pair by pair; the median of those ratios is reported, so that drifts of the
machine's load longer than a pair cancel. Timings are never a pass/fail test.

Run: ``python -m benchmarks.compare_trees --old PATH [--new PATH] [--pairs 3] [--quick]``,
e.g. with ``--old`` a ``git archive`` of the commit before a refactor. Writes
``results/compare_trees.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent

_LOSS_SHAPES = ((32, 51), (256, 51), (4096, 101))


def _probe_loss(quick: bool) -> dict[str, float]:
    import torch

    import hlgauss_torch as H

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    out = {}
    for name, cls in (("hl_gauss", H.HLGaussLoss), ("two_hot", H.TwoHotLoss)):
        for b, k in _LOSS_SHAPES:
            fn = cls(-10.0, 10.0, k)
            x = torch.randn(b, k, generator=g, requires_grad=True)
            y = torch.rand(b, generator=g) * 24 - 12

            def step(fn: Any = fn, x: Any = x, y: Any = y) -> None:
                fn(x, y).backward()
                x.grad = None

            for _ in range(20):
                step()
            reps = 5 if quick else max(20, 2000 * 32 // b)
            blocks = []
            for _ in range(7):
                t = time.perf_counter()
                for _ in range(reps):
                    step()
                blocks.append((time.perf_counter() - t) / reps)
            out[f"{name} fwd+bwd {b}x{k} (s)"] = statistics.median(blocks)
    return out


def _probe_dqn(quick: bool) -> dict[str, float]:
    import gymnasium as gym
    import torch

    from hlgauss_torch.sb3 import HLGaussDQN, minatar_dqn_kwargs
    from hlgauss_torch.sb3.common import maybe_register_minatar

    torch.set_num_threads(1)
    game = "MinAtar/Breakout-v1"
    maybe_register_minatar(game)
    warm, timed = (300, 300) if quick else (1000, 4000)
    out = {}
    for loss in ("hl_gauss", "mse"):
        kw = minatar_dqn_kwargs(loss, tuned=False)
        kw.update(loss=loss, learning_starts=warm // 2)
        model = HLGaussDQN("CnnPolicy", gym.make(game), seed=0, **kw)
        model.learn(warm)
        t = time.perf_counter()
        model.learn(timed, reset_num_timesteps=False)
        out[f"HLGaussDQN {loss}, {timed} steps (s)"] = time.perf_counter() - t
    return out


def _run_probe(tree: Path, probe: str, quick: bool) -> dict[str, float]:
    """One probe in a fresh process importing ``tree``'s package."""
    # this file's probes, loaded by path: the tree may have a ``benchmarks`` package of its own
    code = (
        "import importlib.util as u, json, sys; sys.path.insert(0, sys.argv[1]);"
        "s = u.spec_from_file_location('probes', sys.argv[2]); c = u.module_from_spec(s);"
        "s.loader.exec_module(c);"
        "print(json.dumps(getattr(c, '_probe_' + sys.argv[3])(sys.argv[4] == '1')))"
    )
    env = dict(os.environ, OMP_NUM_THREADS="1")
    args = [sys.executable, "-c", code, str(tree), __file__, probe, "1" if quick else "0"]
    result = subprocess.run(args, capture_output=True, text=True, env=env, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"probe {probe} on {tree} failed:\n{result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def compare(old: Path, new: Path, pairs: int, quick: bool) -> dict[str, Any]:
    """Alternates the trees ``pairs`` times per probe; per figure, the median ratio new / old."""
    raw: dict[str, list[dict[str, float]]] = {"old": [], "new": []}
    for _ in range(pairs):
        for which, tree in (("old", old), ("new", new)):
            figures: dict[str, float] = {}
            for probe in ("loss", "dqn"):
                figures |= _run_probe(tree, probe, quick)
            raw[which].append(figures)
    ratios = {
        key: statistics.median(n[key] / o[key] for o, n in zip(raw["old"], raw["new"]))
        for key in raw["old"][0]
    }
    return {"ratios_new_over_old": ratios, "runs": raw}


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.compare_trees``."""
    from benchmarks._common import environment, quick_mode, write_outputs

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--old", type=Path, required=True, help="the tree to compare against")
    ap.add_argument("--new", type=Path, default=ROOT, help="default: this checkout")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    quick = quick_mode(args.quick)
    pairs = 1 if quick else args.pairs
    result = compare(args.old.resolve(), args.new.resolve(), pairs, quick)
    lines = [
        "# Two source trees side by side",
        "",
        f"old: `{args.old}`; new: `{args.new}`; {pairs} alternating pairs; median over pairs "
        "of the pair's ratio new / old (below 1: the new tree is faster).",
        "",
        "| figure | new / old |",
        "|---|---:|",
    ]
    lines += [f"| {k} | {v:.3f} |" for k, v in result["ratios_new_over_old"].items()]
    payload = {"old": str(args.old), "new": str(args.new), "environment": environment()}
    write_outputs("compare_trees", quick, payload | result, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
