"""The single-file CartPole DQN (``examples/05``), settled: each loss at its best bracketed rate.

Reads the runs of ``rl_diagnose_cartpole`` (10 seeds a variant) and reports:

- each loss over the learning-rate bracket 2.5e-4 (the example's schedule), 1e-3 and 3e-3, its
  best rate (largest mean area) and whether it is bracketed;
- HL-Gauss at its best rate against MSE at its best: area and final measure (mean of the last
  2 windows, the last 10k steps) as ratios of means with 95 % bootstrap intervals (seeds
  resampled within each variant, 10,000 replicates), and P(HL-Gauss > MSE);
- at HL-Gauss's best rate, sigma 2 bins and a padded support against it;
- the collapse after reaching the cap: a run *collapses* when, after its first episode at the
  500-step cap, a later 5k-step window's mean return falls below half of the best window it
  reached after the cap. For each variant: how often, and the mean Q-value and action gap
  (greedy minus second-best Q on the training minibatch) at the cap and in the 5k steps
  before the collapse.

Run: ``python -m benchmarks.cartpole_settle``: writes ``results/cartpole_settle.{json,md}``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks._common import RawStore, write_outputs
from benchmarks.stats import probability_of_improvement

CAP = 500.0
WINDOW = 5_000
FINAL_WINDOWS = 2
REPS = 10_000
#: seeds a variant of the settled comparison
SEEDS = 10
RATES: dict[str, dict[float, str]] = {
    "mse": {2.5e-4: "mse", 1e-3: "mse_lr1e-3", 3e-3: "mse_lr3e-3"},
    "hl_gauss": {2.5e-4: "hl_gauss", 1e-3: "hl_gauss_lr1e-3", 3e-3: "hl_gauss_lr3e-3"},
}
#: what was tried on top of HL-Gauss's best rate (only 1e-3 has them)
ON_TOP = {1e-3: {"sigma2": "hl_gauss_lr1e-3_sigma2", "padded": "hl_gauss_lr1e-3_padded"}}


def final_measure(record: dict[str, Any]) -> float:
    """Mean return over the last ``FINAL_WINDOWS`` windows."""
    return float(np.mean(record["window_curve"][-FINAL_WINDOWS:]))


def _values(records: Sequence[dict[str, Any]], variant: str, key: str) -> np.ndarray:
    runs = sorted((r for r in records if r["variant"] == variant), key=lambda r: r["seed"])
    if key == "final":
        return np.array([final_measure(r) for r in runs])
    return np.array([float(r[key]) for r in runs])


def ratio_ci(x: np.ndarray, y: np.ndarray, reps: int, seed: int = 0) -> list[float]:
    """``mean x / mean y - 1`` (a fraction), with a 95 % bootstrap interval."""
    rng = np.random.default_rng(seed)
    bx = x[rng.integers(0, x.size, (reps, x.size))].mean(1)
    by = y[rng.integers(0, y.size, (reps, y.size))].mean(1)
    boots = bx / by - 1.0
    low, high = np.quantile(boots, [0.025, 0.975])
    return [float(x.mean() / y.mean() - 1.0), float(low), float(high)]


def collapse(record: dict[str, Any]) -> dict[str, Any] | None:
    """Where a run reached the cap and whether (and where) it collapsed after it."""
    returns, ends = record["episode_returns"], record["episode_end_steps"]
    capped = [e for r, e in zip(returns, ends) if r >= CAP]
    if not capped:
        return None
    cap_step = int(capped[0])
    curve = np.asarray(record["window_curve"], dtype=float)
    first = cap_step // WINDOW
    after = curve[first:]
    out: dict[str, Any] = {"cap_step": cap_step, "collapsed": False}
    peak = -np.inf
    for i, v in enumerate(after):
        peak = max(peak, v)
        if v < 0.5 * peak:
            out.update(
                collapsed=True,
                collapse_step=int((first + i) * WINDOW),
                low=float(v),
                peak=float(peak),
            )
            break
    diag = record.get("diagnostics") or []

    def near(lo: int, hi: int, key: str) -> float:
        vals = [d[key] for d in diag if lo <= d["step"] < hi and key in d]
        return float(np.mean(vals)) if vals else float("nan")

    out["q_at_cap"] = near(cap_step - WINDOW, cap_step + 1, "q_mean")
    out["gap_at_cap"] = near(cap_step - WINDOW, cap_step + 1, "action_gap")
    if out["collapsed"]:
        c = out["collapse_step"]
        out["q_before_collapse"] = near(c - WINDOW, c, "q_mean")
        out["gap_before_collapse"] = near(c - WINDOW, c, "action_gap")
    return out


def settle(records: Sequence[dict[str, Any]], reps: int = REPS) -> dict[str, Any]:
    """Every number of the report."""
    best: dict[str, Any] = {}
    for loss, rates in RATES.items():
        means = {
            lr: float(_values(records, v, "area").mean())
            for lr, v in rates.items()
            if _values(records, v, "area").size
        }
        b = max(means, key=lambda lr: means[lr])
        best[loss] = {
            "best_rate": b,
            "best_variant": rates[b],
            "bracketed": min(means) < b < max(means),
            "mean_area_by_rate": {str(k): v for k, v in sorted(means.items())},
            "seeds_by_rate": {str(k): int(_values(records, rates[k], "area").size) for k in means},
            # the best rate's area against each other rate's
            "best_vs_rate": {
                str(k): ratio_ci(
                    _values(records, rates[b], "area"), _values(records, rates[k], "area"), reps
                )
                for k in means
                if k != b
            },
        }
    hv, mv = best["hl_gauss"]["best_variant"], best["mse"]["best_variant"]
    h_area, m_area = _values(records, hv, "area"), _values(records, mv, "area")
    h_fin, m_fin = _values(records, hv, "final"), _values(records, mv, "final")
    out: dict[str, Any] = {
        "best": best,
        "hl_gauss_vs_mse": {
            "area": ratio_ci(h_area, m_area, reps),
            "final": ratio_ci(h_fin, m_fin, reps),
            "p_area": probability_of_improvement(h_area[:, None], m_area[:, None]),
            "seeds_ahead_area": int(sum(a > b for a, b in zip(h_area, m_area))),
            "seeds": [int(h_area.size), int(m_area.size)],
        },
        "on_top_of_best": {},
        "collapse": {},
        "bootstrap_reps": reps,
    }
    for name, v in ON_TOP.get(best["hl_gauss"]["best_rate"], {}).items():
        a = _values(records, v, "area")
        if a.size:
            out["on_top_of_best"][name] = {
                "variant": v,
                "area": ratio_ci(a, h_area, reps),
                "final": ratio_ci(_values(records, v, "final"), h_fin, reps),
                "seeds": int(a.size),
            }
    variants = sorted(
        {v for r in RATES.values() for v in r.values()}
        | {v for d in ON_TOP.values() for v in d.values()}
    )
    for v in variants:
        runs = [r for r in records if r["variant"] == v]
        if not runs:
            continue
        events = [c for c in (collapse(r) for r in runs) if c is not None]
        down = [c for c in events if c["collapsed"]]

        def mean(key: str, items: list[dict[str, Any]]) -> float:
            vals = [c[key] for c in items if np.isfinite(c.get(key, np.nan))]
            return float(np.mean(vals)) if vals else float("nan")

        out["collapse"][v] = {
            "runs": len(runs),
            "reached_cap": len(events),
            "collapsed": len(down),
            "cap_episodes_per_run": float(
                np.mean([sum(x >= CAP for x in r["episode_returns"]) for r in runs])
            ),
            "q_at_cap": mean("q_at_cap", events),
            "gap_at_cap": mean("gap_at_cap", events),
            "q_before_collapse": mean("q_before_collapse", down),
            "gap_before_collapse": mean("gap_before_collapse", down),
        }
    return out


def _ci(t: Sequence[float]) -> str:
    a, b, c = (100.0 * v for v in t)
    return f"{a:+.0f} % [{b:+.0f} %, {c:+.0f} %]"


def report(res: dict[str, Any]) -> str:
    """The markdown page."""
    lines = ["# The single-file CartPole DQN (examples/05), settled", ""]
    for loss, b in res["best"].items():
        by = ", ".join(
            f"{k}: {v:.1f} ({b['seeds_by_rate'][k]} seeds)"
            for k, v in b["mean_area_by_rate"].items()
        )
        lines.append(
            f"- **{loss}**: best rate {b['best_rate']:g}"
            f" ({'bracketed' if b['bracketed'] else 'NOT bracketed'}); mean area {by}"
        )
    c = res["hl_gauss_vs_mse"]
    lines += [
        "",
        f"HL-Gauss at its best against MSE at its best: area {_ci(c['area'])}, final "
        f"(last {FINAL_WINDOWS} windows) {_ci(c['final'])}, P(HL-Gauss > MSE) on area "
        f"{c['p_area']:.2f}, {c['seeds_ahead_area']}/{c['seeds'][0]} seeds ahead (seed by seed).",
        "",
    ]
    for name, d in res["on_top_of_best"].items():
        lines.append(
            f"- On top of HL-Gauss's best rate, {name}: area {_ci(d['area'])},"
            f" final {_ci(d['final'])} ({d['seeds']} seeds)"
        )
    lines += [
        "",
        "| variant | runs | reached cap | collapsed | cap episodes / run | Q at cap |"
        " gap at cap | Q before collapse | gap before collapse |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for v, d in res["collapse"].items():
        lines.append(
            f"| {v} | {d['runs']} | {d['reached_cap']} | {d['collapsed']} | "
            f"{d['cap_episodes_per_run']:.1f} | {d['q_at_cap']:.1f} | {d['gap_at_cap']:.2f} | "
            f"{d['q_before_collapse']:.1f} | {d['gap_before_collapse']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.cartpole_settle``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=REPS)
    args = ap.parse_args(argv)
    store = RawStore("rl_diagnose_cartpole", False)
    records = store.load_all()
    res = settle(records, args.reps)
    plan = [
        (v, s)
        for s in range(SEEDS)
        for v in sorted({*(v for r in RATES.values() for v in r.values()), *ON_TOP[1e-3].values()})
    ]
    have = {(r["variant"], r["seed"]) for r in records}
    payload = {
        "script": "benchmarks/cartpole_settle.py",
        "command": "python -m benchmarks.cartpole_settle",
        "plan": {"planned": len(plan), "done": sum(p in have for p in plan)},
        "config": {"seeds": min(res["hl_gauss_vs_mse"]["seeds"]), "reps": args.reps},
        "source": {"sweep": "rl_diagnose_cartpole", "runs_file": store.write_runs()},
        "summary": res,
    }
    write_outputs("cartpole_settle", False, payload, report(res))
    print(report(res))


if __name__ == "__main__":
    main()
