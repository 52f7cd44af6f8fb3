"""The aggregate statistics of benchmarks/stats.py against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.stats import iqm, probability_of_improvement, stratified_bootstrap_ci


def test_iqm_hand_computed() -> None:
    # 8 values: cut 2 from each end -> mean of 3, 4, 5, 6.
    assert iqm(np.array([[1.0, 100.0], [3.0, 4.0], [5.0, 6.0], [-50.0, 8.0]])) == 4.5
    # 4 values: cut 1 each side.
    assert iqm(np.array([[0.0], [1.0], [2.0], [10.0]])) == 1.5
    scipy_stats = pytest.importorskip("scipy.stats")
    x = np.random.default_rng(0).normal(size=(7, 5))
    assert iqm(x) == pytest.approx(scipy_stats.trim_mean(x.ravel(), 0.25))


def test_probability_of_improvement_hand_computed() -> None:
    x = np.array([[2.0, 1.0], [3.0, 1.0]])
    y = np.array([[1.0, 1.0], [2.0, 2.0]])
    # task 0: pairs (2>1, 2=2, 3>1, 3>2) -> 3.5 / 4; task 1: (1=1, 1<2, 1=1, 1<2) -> 1 / 4
    assert probability_of_improvement(x, y) == pytest.approx((3.5 / 4 + 1 / 4) / 2)
    assert probability_of_improvement(y, x) == pytest.approx(1 - (3.5 / 4 + 1 / 4) / 2)
    with pytest.raises(ValueError):
        probability_of_improvement(x, y[:, :1])


def test_stratified_bootstrap_ci() -> None:
    const = np.full((5, 3), 2.0)
    assert stratified_bootstrap_ci(iqm, const, reps=50) == (2.0, 2.0, 2.0)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(10, 4))
    est, lo, hi = stratified_bootstrap_ci(iqm, x, reps=300)
    assert lo <= est <= hi and hi - lo > 0
    # resampling stays within tasks: a task-constant score matrix has zero-width intervals
    tasks = np.tile(np.arange(4.0), (6, 1))
    assert stratified_bootstrap_ci(np.mean, tasks, reps=50)[1:] == (1.5, 1.5)
