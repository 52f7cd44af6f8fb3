"""The long-run decision rule (benchmarks/long_run_rule.py) on synthetic runs."""

from __future__ import annotations

import math
from typing import Any

import pytest

from benchmarks.long_run_rule import RATES, decide, final_measure, report

GAMES = ("g1", "g2", "g3")


def _runs(variant: str, area: dict[str, float], seeds: int = 4) -> list[dict[str, Any]]:
    out = []
    for g, a in area.items():
        for s in range(seeds):
            value = a * (1.0 + 0.01 * s)  # a little spread, same for every variant
            out.append(
                {
                    "variant": variant,
                    "game": g,
                    "seed": s,
                    "area": value,
                    "window_curve": [value] * 20,
                }
            )
    return out


def _bracket(mse_best: float, hl_best: float, hl_factor: dict[str, float]) -> list[dict[str, Any]]:
    base = dict.fromkeys(GAMES, 10.0)
    recs: list[dict[str, Any]] = []
    for lr, v in RATES["mse"].items():
        recs += _runs(v, {g: a * (1.0 if lr == mse_best else 0.8) for g, a in base.items()})
    for lr, v in RATES["hl_gauss"].items():
        scale = 1.0 if lr == hl_best else 0.7
        recs += _runs(v, {g: a * scale * hl_factor[g] for g, a in base.items()})
    return recs


def test_clear_win_is_recommended() -> None:
    res = decide(_bracket(1e-3, 1e-3, {"g1": 1.2, "g2": 1.3, "g3": 1.25}), GAMES, reps=300)
    assert res["best"]["mse"]["best_rate"] == 1e-3 and res["best"]["mse"]["bracketed"]
    assert res["compared"] == {"hl_gauss": "hl_gauss_lr1e-3", "mse": "mse"}
    assert res["p_area"][0] == 1.0
    # geometric mean of 1.2, 1.3, 1.25 and, without the largest (g2), of 1.2 and 1.25
    assert res["area_geomean"][0] == pytest.approx((1.2 * 1.3 * 1.25) ** (1 / 3) - 1)
    assert res["area_geomean_without_largest"][0] == pytest.approx(math.sqrt(1.2 * 1.25) - 1)
    assert res["recommend_hl_gauss"]
    assert "HL-Gauss is recommended" in report(res)


def test_one_game_carrying_the_lead_is_not_enough() -> None:
    res = decide(_bracket(1e-3, 1e-3, {"g1": 3.0, "g2": 0.95, "g3": 0.97}), GAMES, reps=300)
    assert res["largest_game"] == "g1"
    assert not res["checks"]["without_largest_above_zero"]
    assert not res["recommend_hl_gauss"]
    assert "MSE stays" in report(res)


def test_best_rate_at_the_edge_is_not_bracketed() -> None:
    res = decide(_bracket(3e-4, 1e-3, {"g1": 1.2, "g2": 1.3, "g3": 1.25}), GAMES, reps=100)
    assert res["best"]["mse"]["best_rate"] == 3e-4
    assert not res["best"]["mse"]["bracketed"]
    assert not res["recommend_hl_gauss"]


def test_final_measure_is_the_mean_of_the_last_ten_windows() -> None:
    assert final_measure({"window_curve": [0.0] * 10 + list(range(10))}) == 4.5
