"""The single-file CartPole DQN where swapping in HL-Gauss made a new user's agent worse.

The agent is ``examples/05_plain_pytorch_dqn.py``'s ``train()`` with Adam at 2.5e-4
(``SCHEDULE``; the example's default is now 1e-3, the best rate found here), batch 128, one
update every 10 steps, target copied every 500 steps, 50k steps, 10k-step warm-up, epsilon
decayed over half the run. Each
variant changes one setting for one loss; MSE gets the same learning-rate, Adam-eps and
target-sync sweep as HL-Gauss. Two more variants combine the two settings that helped HL-Gauss
most (learning rate 1e-3, sigma 2 or 4 bins) and are compared with MSE at its best learning
rate too. 5 seeds per variant. Diagnostics as in ``rl_diagnose.py``,
on the training minibatch every ``DIAG_EVERY`` steps.

Run: ``python -m benchmarks.rl_diagnose_cartpole [--quick] [--workers 2]``. Resumable: each
finished (variant, seed) run is saved under ``results/rl_diagnose_cartpole/raw``.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path
from types import ModuleType
from typing import Any

from benchmarks._common import RawStore, environment, quick_mode, run_pool, write_outputs
from benchmarks.rl_diagnose import learning_record
from benchmarks.rl_diagnose import summarise as _summarise

GAME = "CartPole-v1"
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "05_plain_pytorch_dqn.py"
WINDOW = 5_000
DIAG_EVERY = 1_000
FULL_STEPS, QUICK_STEPS = 50_000, 2_000
BOOTSTRAP_REPS = 10_000
#: the schedule every variant starts from: the single-file agents' usual Adam step, which the
#: example shipped with when a new user's agent got worse (its default is now the best rate)
SCHEDULE: dict[str, Any] = {"learning_rate": 2.5e-4}

VARIANTS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "mse": ("mse", "default", {}),
    "mse_lr6.25e-5": ("mse", "learning rate", {"learning_rate": 6.25e-5}),
    "mse_lr1e-3": ("mse", "learning rate", {"learning_rate": 1e-3}),
    "mse_lr3e-3": ("mse", "learning rate", {"learning_rate": 3e-3}),
    "mse_eps3.125e-4": ("mse", "Adam eps", {"adam_eps": 3.125e-4}),
    "mse_sync100": ("mse", "target sync", {"target_every": 100}),
    "hl_gauss": ("hl_gauss", "default", {}),
    "hl_gauss_padded": ("hl_gauss", "support padded", {"padded": True}),
    "hl_gauss_init0": ("hl_gauss", "initial prediction 0", {"init_value": 0.0}),
    "hl_gauss_sigma2": ("hl_gauss", "sigma / bin width", {"sigma_ratio": 2.0}),
    "hl_gauss_sigma4": ("hl_gauss", "sigma / bin width", {"sigma_ratio": 4.0}),
    "hl_gauss_lr6.25e-5": ("hl_gauss", "learning rate", {"learning_rate": 6.25e-5}),
    "hl_gauss_lr1e-3": ("hl_gauss", "learning rate", {"learning_rate": 1e-3}),
    "hl_gauss_lr3e-3": ("hl_gauss", "learning rate", {"learning_rate": 3e-3}),
    "hl_gauss_eps3.125e-4": ("hl_gauss", "Adam eps", {"adam_eps": 3.125e-4}),
    "hl_gauss_sync100": ("hl_gauss", "target sync", {"target_every": 100}),
    "mse_categorical": ("mse_categorical", "representation vs loss", {}),
    "mse_categorical_lr1e-3": ("mse_categorical", "learning rate", {"learning_rate": 1e-3}),
    # the two factors that helped HL-Gauss most here, together
    "hl_gauss_lr1e-3_sigma2": (
        "hl_gauss",
        "learning rate 1e-3 + sigma 2",
        {"learning_rate": 1e-3, "sigma_ratio": 2.0},
    ),
    "hl_gauss_lr1e-3_sigma4": (
        "hl_gauss",
        "learning rate 1e-3 + sigma 4",
        {"learning_rate": 1e-3, "sigma_ratio": 4.0},
    ),
    "hl_gauss_lr1e-3_padded": (
        "hl_gauss",
        "learning rate 1e-3 + support padded",
        {"learning_rate": 1e-3, "padded": True},
    ),
}
BASELINE = {"mse": "mse", "hl_gauss": "hl_gauss", "mse_categorical": "hl_gauss"}
#: each combination against MSE at its best learning rate and against HL-Gauss at the same
#: rate; and mse_categorical at its best (2.5e-4) against MSE at its best
EXTRA_PAIRS = (
    *(
        (v, b)
        for v in ("hl_gauss_lr1e-3_sigma2", "hl_gauss_lr1e-3_sigma4", "hl_gauss_lr1e-3_padded")
        for b in ("mse_lr1e-3", "hl_gauss_lr1e-3")
    ),
    ("mse_categorical", "mse_lr1e-3"),
)


def load_example() -> ModuleType:
    """``examples/05_plain_pytorch_dqn.py`` as a module (examples are not a package)."""
    spec = importlib.util.spec_from_file_location("plain_pytorch_dqn", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_one(job: tuple[str, int, bool]) -> tuple[str, dict[str, Any]]:
    """Trains one (variant, seed) and returns its record."""
    variant, seed, quick = job
    import torch

    from hlgauss_torch import functional as F

    torch.set_num_threads(1)
    example = load_example()
    loss, _, overrides = VARIANTS[variant]
    steps = QUICK_STEPS if quick else FULL_STEPS
    cfg = example.Config(loss=loss, seed=seed, total_steps=steps, **(SCHEDULE | overrides))
    if quick:
        cfg.learning_starts = 500
    every = DIAG_EVERY if not quick else 200
    diag: list[dict[str, float]] = []

    def on_update(
        step: int, out: Any, taken: Any, td_target: Any, d: Any, r: Any, net: Any
    ) -> None:
        if step % every:
            return
        # a scalar head (no loss object) outputs Q values, a categorical one logits
        q = out if net_centers is None else F.value_from_logits(out, net_centers)
        q_taken = taken if net_centers is None else F.value_from_logits(taken, net_centers)
        top2 = q.topk(2, dim=1).values
        done = d > 0.5
        grads = [p.grad.norm() for p in net.parameters() if p.grad is not None]
        rec = {
            "step": step,
            "grad_norm": float(torch.stack(grads).norm()),
            "action_gap": float((top2[:, 0] - top2[:, 1]).mean()),
            "terminal_q_error": float((q_taken - r)[done].mean()) if done.any() else float("nan"),
            "q_mean": float(q_taken.mean()),
        }
        if taken.dim() == 2:
            rec["entropy"] = float(F.categorical_entropy(taken).mean())
        diag.append(rec)

    loss_fn = example.make_loss(cfg)
    net_centers = None if loss_fn is None else loss_fn.centers
    start = time.perf_counter()
    log = example.train(cfg, on_update=on_update)
    wall = time.perf_counter() - start
    record = learning_record(
        log["episode_returns"],
        log["episode_end_steps"],
        steps,
        WINDOW if not quick else 500,
        game=GAME,
        variant=variant,
        loss=loss,
        factor=VARIANTS[variant][1],
        seed=seed,
        diagnostics=diag,
        wall_s=wall,
        hyperparameters={k: str(v) for k, v in vars(cfg).items()},
    )
    return f"{variant}__{seed}", record


def main(argv: list[str] | None = None) -> None:
    """Runs the missing (variant, seed) pairs, then writes the tables."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--variants", nargs="*", default=None, help="a subset of the variants")
    ap.add_argument("--no-train", action="store_true", help="only summarise saved runs")
    args = ap.parse_args(argv)
    quick = quick_mode(args.quick)
    seeds = args.seeds or (1 if quick else 5)
    variants = args.variants or (["mse", "hl_gauss"] if quick else list(VARIANTS))
    store = RawStore("rl_diagnose_cartpole", quick)
    jobs = [(v, s, quick) for s in range(seeds) for v in variants]
    todo = [] if args.no_train else [j for j in jobs if not store.has(f"{j[0]}__{j[1]}")]
    start = time.perf_counter()
    run_pool(store, run_one, todo, args.workers, "cartpole runs")
    records = [r for r in store.load_all() if r["seed"] < seeds and r["variant"] in variants]
    summary, table = _summarise(
        records,
        200 if quick else BOOTSTRAP_REPS,
        variants={v: VARIANTS[v] for v in variants},
        baseline=BASELINE,
        games=(GAME,),
        title="The single-file CartPole DQN (examples/05): one-factor diagnosis",
        window=WINDOW,
        extra_pairs=EXTRA_PAIRS,
    )
    full_seeds, full_variants = (1, ["mse", "hl_gauss"]) if quick else (5, list(VARIANTS))
    plan = [f"{v}__{s}" for s in range(full_seeds) for v in full_variants]
    command = "python -m benchmarks.rl_diagnose_cartpole --no-train"
    payload = {
        "script": "benchmarks/rl_diagnose_cartpole.py",
        "command": command,
        "plan": {"planned": len(plan), "done": sum(store.has(k) for k in plan)},
        "config": {
            "variants": {v: VARIANTS[v] for v in variants},
            "seeds": seeds,
            "steps": QUICK_STEPS if quick else FULL_STEPS,
            "window": WINDOW,
        },
        "environment": environment(),
        "summary": summary,
        "runs": records,
        "wall_s_this_invocation": time.perf_counter() - start,
    }
    complete = seeds == full_seeds and set(variants) == set(full_variants)
    write_outputs(
        "rl_diagnose_cartpole", quick, payload, table, store, complete=complete, command=command
    )
    print(table)


if __name__ == "__main__":
    main()
