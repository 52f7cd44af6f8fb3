"""The collapse detector and the bracket of benchmarks/cartpole_settle.py on synthetic runs."""

from __future__ import annotations

from typing import Any

from benchmarks.cartpole_settle import RATES, collapse, settle


def _run(variant: str, seed: int, curve: list[float], cap_at: int | None) -> dict[str, Any]:
    returns, ends = [20.0, 30.0], [1000, 2000]
    if cap_at is not None:
        returns.append(500.0)
        ends.append(cap_at)
    diag = [{"step": s, "q_mean": s / 1000.0, "action_gap": 1.0} for s in range(0, 50_001, 1000)]
    area = float(sum(curve) / len(curve))
    return {
        "variant": variant,
        "seed": seed,
        "window_curve": curve,
        "area": area,
        "episode_returns": returns,
        "episode_end_steps": ends,
        "diagnostics": diag,
    }


def test_collapse_after_the_cap() -> None:
    curve = [20, 50, 300, 400, 150, 120, 300, 300, 300, 300]
    c = collapse(_run("x", 0, curve, cap_at=12_000))
    assert c is not None and c["collapsed"]
    assert c["cap_step"] == 12_000 and c["collapse_step"] == 20_000
    assert c["peak"] == 400 and c["low"] == 150
    assert c["q_before_collapse"] == sum(range(15, 20)) / 5  # steps 15k-19k


def test_no_cap_no_event_and_holding_is_not_a_collapse() -> None:
    assert collapse(_run("x", 0, [10.0] * 10, cap_at=None)) is None
    held = collapse(_run("x", 0, [20, 50, 300, 400, 350, 380, 300, 310, 320, 330], 12_000))
    assert held is not None and not held["collapsed"]


def test_best_rate_and_comparison() -> None:
    recs = []
    for loss, rates in RATES.items():
        for lr, v in rates.items():
            level = {2.5e-4: 100.0, 1e-3: 200.0, 3e-3: 150.0}[lr] * (
                1.1 if loss == "hl_gauss" else 1
            )
            recs += [_run(v, s, [level] * 10, None) for s in range(4)]
    res = settle(recs, reps=200)
    assert res["best"]["hl_gauss"]["best_variant"] == "hl_gauss_lr1e-3"
    assert res["best"]["mse"]["bracketed"]
    assert abs(res["hl_gauss_vs_mse"]["area"][0] - 0.1) < 1e-9
    assert res["hl_gauss_vs_mse"]["p_area"] == 1.0
