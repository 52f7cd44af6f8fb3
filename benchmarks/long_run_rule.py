"""The decision rule for the long-run recipe, applied to the 250k-step learning-rate bracket.

The rule is fixed in ``benchmarks/README.md`` ("The long run") before the bracket ran: with each
loss at its best rate inside a bracket, HL-Gauss is recommended over MSE only if

1. P(HL-Gauss > MSE) on the area has a 95 % stratified-bootstrap interval above 0.5;
2. the geometric mean of the per-game area ratios without the game where HL-Gauss gains most
   still favours HL-Gauss with an interval above 0 (ratio above 1);
3. the final measure (mean of the last 10 windows) is not worse: the interval of its geometric
   mean ratio does not lie wholly below 1.

A loss's best rate is the one with the largest geometric mean over games of its mean area; it
is *bracketed* when a lower and a higher rate were both tried. Reported beside the rule, per game
and for each loss: the sensitivity to the learning rate (worst over best area inside the bracket).
Bootstraps resample seeds within each game (stratified), 10,000 replicates.

Run: ``python -m benchmarks.long_run_rule [--reps N]``: reads the saved runs of ``rl_long`` and
writes ``results/rl_long_rule.{json,md}``.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from benchmarks._common import RawStore, write_outputs
from benchmarks.stats import probability_of_improvement

GAMES = (
    "MinAtar/Breakout-v1",
    "MinAtar/Asterix-v1",
    "MinAtar/Freeway-v1",
    "MinAtar/SpaceInvaders-v1",
)
#: each loss's variants by learning rate (the recipe variant is the rate it ships with)
RATES: dict[str, dict[float, str]] = {
    "mse": {3e-4: "mse_lr3e-4", 1e-3: "mse", 3e-3: "mse_lr3e-3"},
    "hl_gauss": {3e-4: "hl_gauss_lr3e-4", 1e-3: "hl_gauss_lr1e-3", 3e-3: "hl_gauss"},
}
#: the seeds a game the rule asks of each variant of the bracket (``benchmarks/README.md``)
BRACKET_SEEDS = {
    "mse_lr3e-4": 3,
    "mse": 5,
    "mse_lr3e-3": 3,
    "hl_gauss_lr3e-4": 3,
    "hl_gauss_lr1e-3": 5,
    "hl_gauss": 5,
}
FINAL_WINDOWS = 10
REPS = 10_000


def final_measure(record: dict[str, Any], windows: int = FINAL_WINDOWS) -> float:
    """Mean return over the last ``windows`` windows of a run's learning curve."""
    curve = record["window_curve"]
    return float(np.mean(curve[-windows:]))


def scores(
    records: Sequence[dict[str, Any]],
    variant: str,
    games: Sequence[str],
    measure: Callable[[dict[str, Any]], float],
) -> list[np.ndarray]:
    """One array of per-seed scores per game (seeds sorted; games may differ in seed count)."""
    out = []
    for g in games:
        runs = sorted(
            (r for r in records if r["variant"] == variant and r["game"] == g),
            key=lambda r: r["seed"],
        )
        out.append(np.array([measure(r) for r in runs], dtype=float))
    return out


def _area(r: dict[str, Any]) -> float:
    return float(r["area"])


def log_ratio(x: list[np.ndarray], y: list[np.ndarray], drop: int | None = None) -> float:
    """Mean over games of ``log(mean x / mean y)`` (log of the geometric mean ratio)."""
    terms = [math.log(a.mean() / b.mean()) for i, (a, b) in enumerate(zip(x, y)) if i != drop]
    return float(np.mean(terms))


def prob_improvement(x: list[np.ndarray], y: list[np.ndarray]) -> float:
    """P(X > Y) averaged over games; games may hold different numbers of seeds."""
    return float(
        np.mean([probability_of_improvement(a[:, None], b[:, None]) for a, b in zip(x, y)])
    )


def bootstrap(
    stat: Callable[[list[np.ndarray], list[np.ndarray]], float],
    x: list[np.ndarray],
    y: list[np.ndarray],
    reps: int,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Estimate and 95 % interval of ``stat``, resampling seeds within each game and loss."""
    rng = np.random.default_rng(seed)
    point = stat(x, y)
    boots = np.empty(reps)
    for i in range(reps):
        xs = [a[rng.integers(0, a.size, a.size)] for a in x]
        ys = [b[rng.integers(0, b.size, b.size)] for b in y]
        boots[i] = stat(xs, ys)
    low, high = np.quantile(boots, [0.025, 0.975])
    return float(point), float(low), float(high)


def best_rate(records: Sequence[dict[str, Any]], loss: str, games: Sequence[str]) -> dict[str, Any]:
    """The loss's best rate by geometric mean area over games, and whether it is bracketed."""
    means: dict[float, float] = {}
    seeds: dict[float, list[int]] = {}
    for lr, v in RATES[loss].items():
        per_game = scores(records, v, games, _area)
        if all(a.size for a in per_game):
            means[lr] = float(np.exp(np.mean([np.log(a.mean()) for a in per_game])))
            seeds[lr] = [int(a.size) for a in per_game]
    if not means:
        raise ValueError(f"no complete rate for {loss}: run the bracket first")
    best = max(means, key=lambda lr: means[lr])
    tried = sorted(means)
    bracketed = tried[0] < best < tried[-1]
    worst = min(means.values())
    return {
        "best_rate": best,
        "best_variant": RATES[loss][best],
        "bracketed": bracketed,
        "geomean_area_by_rate": {str(k): v for k, v in sorted(means.items())},
        "seeds_by_rate": {str(k): v for k, v in sorted(seeds.items())},
        "sensitivity_worst_over_best": worst / means[best],
    }


def decide(
    records: Sequence[dict[str, Any]], games: Sequence[str] = GAMES, reps: int = REPS
) -> dict[str, Any]:
    """Applies the rule; returns every number it rests on and the verdict."""
    best = {loss: best_rate(records, loss, games) for loss in RATES}
    hv, mv = best["hl_gauss"]["best_variant"], best["mse"]["best_variant"]
    ha, ma = scores(records, hv, games, _area), scores(records, mv, games, _area)
    hf, mf = scores(records, hv, games, final_measure), scores(records, mv, games, final_measure)
    per_game = {
        g: {
            "hl_gauss_area": float(a.mean()),
            "mse_area": float(b.mean()),
            "area_ratio": float(a.mean() / b.mean()),
            "hl_gauss_final": float(c.mean()),
            "mse_final": float(d.mean()),
            "seeds": [int(a.size), int(b.size)],
        }
        for g, a, b, c, d in zip(games, ha, ma, hf, mf)
    }
    largest = int(np.argmax([float(a.mean() / b.mean()) for a, b in zip(ha, ma)]))
    p = bootstrap(prob_improvement, ha, ma, reps)
    geo = bootstrap(log_ratio, ha, ma, reps)
    geo_wo = bootstrap(lambda x, y: log_ratio(x, y, drop=largest), ha, ma, reps)
    fin = bootstrap(log_ratio, hf, mf, reps)

    def pct(t: tuple[float, float, float]) -> list[float]:
        return [math.exp(v) - 1.0 for v in t]

    checks = {
        "bracketed": all(b["bracketed"] for b in best.values()),
        "p_interval_above_half": p[1] > 0.5,
        "without_largest_above_zero": geo_wo[1] > 0.0,
        "final_not_worse": fin[2] >= 0.0,
    }
    return {
        "best": best,
        "compared": {"hl_gauss": hv, "mse": mv},
        "per_game": per_game,
        "largest_game": games[largest],
        "p_area": list(p),
        "area_geomean": pct(geo),
        "area_geomean_without_largest": pct(geo_wo),
        "final_geomean": pct(fin),
        "checks": checks,
        "recommend_hl_gauss": all(checks.values()),
        "bootstrap_reps": reps,
    }


def _fmt(t: Sequence[float], unit: str = " %", signed: bool = True) -> str:
    f = "{:+.0f}" if signed else "{:.2f}"
    v = [100.0 * x for x in t] if signed else list(t)
    return f"{f.format(v[0])}{unit} [{f.format(v[1])}{unit}, {f.format(v[2])}{unit}]"


def report(result: dict[str, Any]) -> str:
    """The markdown page of :func:`decide`'s result."""
    lines = ["# The long-run rule (250k steps, four MinAtar games)", ""]
    for loss, b in result["best"].items():
        rates = ", ".join(
            f"{lr}: {v:.3g} ({'/'.join(map(str, result['best'][loss]['seeds_by_rate'][lr]))} seeds)"
            for lr, v in b["geomean_area_by_rate"].items()
        )
        status = "bracketed" if b["bracketed"] else "NOT bracketed"
        sens = b["sensitivity_worst_over_best"]
        lines.append(
            f"- **{loss}**: best rate {b['best_rate']:g} ({status}); geometric-mean area by"
            f" rate {rates}; worst/best area {sens:.2f}"
        )
    lines += [
        "",
        "| game | HL-Gauss area | MSE area | ratio | HL-Gauss final | MSE final | seeds |",
        "|---|---|---|---|---|---|---|",
    ]
    for g, d in result["per_game"].items():
        lines.append(
            f"| {g.split('/')[-1]} | {d['hl_gauss_area']:.2f} | {d['mse_area']:.2f} | "
            f"{d['area_ratio']:.2f} | {d['hl_gauss_final']:.2f} | {d['mse_final']:.2f} | "
            f"{d['seeds'][0]}/{d['seeds'][1]} |"
        )
    c = result["checks"]
    lines += [
        "",
        f"1. P(HL-Gauss > MSE) on area: {_fmt(result['p_area'], '', signed=False)}"
        f" -> {'met' if c['p_interval_above_half'] else 'not met'}",
        f"2. Area, geometric mean of per-game ratios: {_fmt(result['area_geomean'])};"
        f" without {result['largest_game'].split('/')[-1]}: "
        f"{_fmt(result['area_geomean_without_largest'])}"
        f" -> {'met' if c['without_largest_above_zero'] else 'not met'}",
        f"3. Final measure (last {FINAL_WINDOWS} windows), geometric mean ratio: "
        f"{_fmt(result['final_geomean'])} -> {'met' if c['final_not_worse'] else 'not met'}",
        f"- Both best rates bracketed: {'yes' if c['bracketed'] else 'no'}",
        "",
        "**Verdict: "
        + (
            "HL-Gauss is recommended for runs this long.**"
            if result["recommend_hl_gauss"]
            else "the rule is not met; MSE stays the recommended long-run loss.**"
        ),
        f"(compared: {result['compared']['hl_gauss']} against {result['compared']['mse']}; "
        f"{result['bootstrap_reps']} stratified bootstrap replicates)",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.long_run_rule``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=REPS)
    args = ap.parse_args(argv)
    store = RawStore("rl_long", False)
    records = store.load_all()
    result = decide(records, reps=args.reps)
    plan = [(v, g, s) for v, n in BRACKET_SEEDS.items() for g in GAMES for s in range(n)]
    have = {(r["variant"], r["game"], r["seed"]) for r in records}
    payload = {
        "script": "benchmarks/long_run_rule.py",
        "command": "python -m benchmarks.long_run_rule",
        "plan": {"planned": len(plan), "done": sum(p in have for p in plan)},
        "config": {
            "seeds": min(min(d["seeds"]) for d in result["per_game"].values()),
            "bracket_seeds": BRACKET_SEEDS,
            "reps": args.reps,
        },
        "source": {"sweep": "rl_long", "runs_file": store.write_runs()},
        "summary": result,
    }
    write_outputs("rl_long_rule", False, payload, report(result))
    print(report(result))


if __name__ == "__main__":
    main()
