"""The quick mode of every evidence and throughput script runs and writes its results."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from _helpers import ROOT

RESULTS = ROOT / "benchmarks" / "results"

pytest.importorskip("sklearn")
pytest.importorskip("matplotlib")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("module", "keys"),
    [
        ("noisy_targets", {"config", "environment", "summary", "runs"}),
        ("ablations", {"config", "environment", "grid_rmse", "representation", "runs"}),
        ("nonstationarity", {"config", "environment", "summary", "runs"}),
        ("rl_compare", {"config", "environment", "summary", "runs"}),
        ("dqn_throughput", {"config", "environment", "summary", "runs"}),
        ("target_range", {"config", "environment", "summary", "runs"}),
        ("rl_diagnose", {"config", "environment", "summary", "runs"}),
        ("rl_diagnose_cartpole", {"config", "environment", "summary", "runs"}),
        ("rl_noise", {"config", "environment", "summary", "runs"}),
        ("rl_scale", {"config", "environment", "summary", "runs"}),
        ("rl_long", {"config", "environment", "summary", "runs"}),
    ],
)
def test_quick_mode_writes_results(module: str, keys: set[str]) -> None:
    if module.startswith("rl_") or module in ("dqn_throughput", "target_range"):
        pytest.importorskip("stable_baselines3")
        pytest.importorskip("minatar")
    env = {**os.environ, "HLGAUSS_QUICK": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, "-m", f"benchmarks.{module}", "--quick"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    payload = json.loads((RESULTS / f"{module}_quick.json").read_text())
    assert keys <= payload.keys()
    assert payload["runs"], "no runs recorded"
    assert (RESULTS / f"{module}_quick.md").read_text().startswith("# ")


def test_window_curve_weighs_windows_not_episodes() -> None:
    from benchmarks.rl_diagnose import window_curve

    # three short episodes end in the first window, one long one in the third; the second
    # window sees no episode end and carries the first window's mean
    curve = window_curve([1.0, 2.0, 3.0, 10.0], [10, 20, 30, 250], steps=300, window=100)
    assert curve.tolist() == [2.0, 2.0, 10.0]
    assert window_curve([], [], steps=200, window=100).tolist() == [0.0, 0.0]


def test_noisy_reward_leaves_the_logged_returns_clean() -> None:
    gym = pytest.importorskip("gymnasium")
    from stable_baselines3.common.monitor import Monitor

    from benchmarks.rl_diagnose import NoisyReward

    env = NoisyReward(Monitor(gym.make("CartPole-v1")), scale=1.0, seed=0)
    env.reset(seed=0)
    seen, done = [], False
    while not done:
        _, r, term, trunc, _ = env.step(0)
        seen.append(r)
        done = term or trunc
    logged = env.get_wrapper_attr("get_episode_rewards")()
    assert logged == [float(len(seen))]  # CartPole pays exactly 1 a step
    # zero-mean noise of spread 1 around CartPole's reward of 1
    assert all(0.5 <= r < 1.5 for r in seen) and len(set(seen)) == len(seen)


def test_sweeps_copy_identical_runs_instead_of_training_them_again(tmp_path, monkeypatch) -> None:
    pytest.importorskip("stable_baselines3")
    from benchmarks import _common, rl_diagnose
    from benchmarks.rl_noise import VARIANTS as NOISE_VARIANTS

    monkeypatch.setattr(_common, "RESULTS", tmp_path)
    game = "MinAtar/Breakout-v1"
    # the noiseless run of the shipped recipe is a learning-rate variant of the diagnosis
    spec = NOISE_VARIANTS["hl_gauss_noise0"]
    loss, cfg, steps = rl_diagnose.config("hl_gauss_noise0", True, game, spec)
    hyper = {k: str(v) for k, v in cfg.items()} | {"overrides": "{'learning_rate': 0.001}"}
    source = _common.RawStore("rl_diagnose", True)
    source.save(
        "run",
        dict(
            game=game,
            variant="hl_gauss_lr1e-3",
            loss=loss,
            seed=0,
            steps=steps,
            hyperparameters=hyper,
            area=1.0,
        ),
    )
    store = _common.RawStore("rl_noise", True)
    same = (game, "hl_gauss_noise0", 0, True, None, NOISE_VARIANTS["hl_gauss_noise0"])
    noisy = (game, "hl_gauss_noise1", 0, True, None, NOISE_VARIANTS["hl_gauss_noise1"])
    other_seed = (game, "hl_gauss_noise0", 1, True, None, NOISE_VARIANTS["hl_gauss_noise0"])
    left = rl_diagnose._reuse_runs(store, [same, noisy, other_seed], ("rl_diagnose",), True)
    assert left == [noisy, other_seed]
    (copied,) = store.load_all()
    assert copied["variant"] == "hl_gauss_noise0" and copied["area"] == 1.0
    assert copied["reused_from"] == "rl_diagnose: hl_gauss_lr1e-3 seed 0"


def test_long_run_trains_each_loss_with_its_shipped_recipe() -> None:
    pytest.importorskip("stable_baselines3")
    from benchmarks.rl_diagnose import config
    from benchmarks.rl_long import LOSSES, VARIANTS
    from hlgauss_torch.sb3 import minatar_dqn_kwargs

    for loss in LOSSES:
        got_loss, cfg, _ = config(loss, False, "MinAtar/Breakout-v1", VARIANTS[loss])
        n_envs = cfg.pop("n_envs", 1)  # if vectorised, the same updates per transition
        cfg["train_freq"] *= n_envs
        assert {"loss": got_loss, **cfg} == minatar_dqn_kwargs(loss)


def test_vectorised_variant_keeps_the_updates_per_transition() -> None:
    pytest.importorskip("stable_baselines3")
    from benchmarks.rl_diagnose import config

    spec = ("hl_gauss", "vectorised envs", {"n_envs": 4})
    _, one, _ = config("hl_gauss", False, "MinAtar/Breakout-v1")
    _, four, _ = config("hl_gauss_vec4", False, "MinAtar/Breakout-v1", spec)
    assert one["train_freq"] == 4 * four["train_freq"] and four["n_envs"] == 4
    assert one["gradient_steps"] == four["gradient_steps"]
    assert one["target_update_interval"] == four["target_update_interval"]
    with pytest.raises(ValueError, match="n_envs=3 must divide train_freq=4"):
        config("x", False, "MinAtar/Breakout-v1", ("hl_gauss", "", {"n_envs": 3}))


def test_vectorised_run_logs_episodes_at_their_global_step() -> None:
    pytest.importorskip("minatar")
    from benchmarks.rl_diagnose import run_one

    job = ("MinAtar/Breakout-v1", "hl_gauss_vec4", 0, True, 600, ("hl_gauss", "vec", {"n_envs": 4}))
    _, rec = run_one(job)
    ends = rec["episode_end_steps"]
    assert ends == sorted(ends) and 0 < ends[-1] <= 600 and ends[0] % 4 == 0
    assert len(rec["episode_returns"]) == len(ends) > 4
    assert rec["hyperparameters"]["n_envs"] == "4"


def _fake_runs(areas: dict[tuple[str, str], list[float]]) -> list[dict]:
    return [
        {"game": g, "variant": v, "seed": s, "area": a, "final_window": a, "diagnostics": []}
        for (g, v), xs in areas.items()
        for s, a in enumerate(xs)
    ]


def test_sweep_effects_are_averaged_within_a_benchmark_family_only() -> None:
    pytest.importorskip("gymnasium")
    from benchmarks.rl_diagnose import summarise

    games = ("CartPole-v1", "MinAtar/Breakout-v1", "MinAtar/Asterix-v1")
    variants = {"mse": ("mse", "default", {}), "hl_gauss": ("hl_gauss", "default", {})}
    records = _fake_runs(
        {
            ("CartPole-v1", "mse"): [100.0, 100.0, 100.0],
            ("CartPole-v1", "hl_gauss"): [300.0, 300.0, 300.0],
            ("MinAtar/Breakout-v1", "mse"): [2.0, 2.0, 2.0],
            ("MinAtar/Breakout-v1", "hl_gauss"): [3.0, 3.0, 3.0],
            ("MinAtar/Asterix-v1", "mse"): [4.0, 4.0, 4.0],
            ("MinAtar/Asterix-v1", "hl_gauss"): [3.0, 3.0, 3.0],
        }
    )
    baseline = {"mse": "mse", "hl_gauss": "hl_gauss"}
    summary, table = summarise(records, 50, variants, baseline, games, "t")
    effects = summary["effects"]
    assert set(effects) == {"classic control", "MinAtar"}
    # CartPole +200 %, MinAtar (+50 % - 25 %) / 2: a mean over all three would be +75 %
    assert effects["classic control"]["hl_gauss_vs_mse"]["area"][0] == pytest.approx(2.0)
    assert effects["MinAtar"]["hl_gauss_vs_mse"]["area"][0] == pytest.approx(0.125)
    assert "MinAtar, mean over its games" in table


def test_sweep_reports_the_extra_pairs_it_is_given() -> None:
    pytest.importorskip("gymnasium")
    from benchmarks.rl_diagnose import summarise

    variants = {
        "mse": ("mse", "default", {}),
        "mse_lr1e-3": ("mse", "learning rate", {"learning_rate": 1e-3}),
        "hl_gauss": ("hl_gauss", "default", {}),
        "hl_gauss_combo": ("hl_gauss", "lr + sigma", {"learning_rate": 1e-3, "sigma_ratio": 2}),
    }
    records = _fake_runs(
        {
            ("CartPole-v1", "mse"): [100.0] * 3,
            ("CartPole-v1", "mse_lr1e-3"): [200.0] * 3,
            ("CartPole-v1", "hl_gauss"): [50.0] * 3,
            ("CartPole-v1", "hl_gauss_combo"): [300.0] * 3,
        }
    )
    baseline = {"mse": "mse", "hl_gauss": "hl_gauss"}
    pairs = (("hl_gauss_combo", "mse_lr1e-3"), ("absent", "mse"))
    summary, table = summarise(
        records, 50, variants, baseline, ("CartPole-v1",), "t", extra_pairs=pairs
    )
    effects = summary["effects"]["classic control"]
    assert effects["hl_gauss_combo_vs_hl_gauss"]["area"][0] == pytest.approx(5.0)
    # no MSE twin has the same settings: only the extra pair compares it with MSE at its best
    assert effects["hl_gauss_combo_vs_mse_lr1e-3"]["area"][0] == pytest.approx(0.5)
    assert "absent_vs_mse" not in effects
    assert "| hl_gauss_combo | lr + sigma | mse_lr1e-3 | 3 | +50%" in table


def test_sweep_figure_keeps_one_colour_a_variant_in_every_panel(tmp_path, monkeypatch) -> None:
    pytest.importorskip("matplotlib")
    import matplotlib.figure

    from benchmarks.rl_diagnose import plot

    def run(variant: str, with_entropy: bool) -> dict:
        diag = {"step": 10, "terminal_q_error": 1.0} | ({"entropy": 2.0} if with_entropy else {})
        return {
            "game": "CartPole-v1",
            "variant": variant,
            "steps": 20,
            "window_curve": [1.0, 2.0],
            "diagnostics": [diag],
        }

    saved = []
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, *a, **k: saved.append(fig))
    # MSE has no entropy line: the variants after it must keep their colours in that panel
    records = [run("mse", False), run("hl_gauss", True), run("c51", True)]
    plot(records, tmp_path / "f.png", ("CartPole-v1",), ("mse", "hl_gauss", "c51"))
    curves, entropy, q_error = (ax for ax in saved[0].axes)
    colour = {line.get_label(): line.get_color() for line in curves.lines}
    assert len(set(colour.values())) == 3
    assert [line.get_label() for line in entropy.lines] == ["hl_gauss", "c51"]
    for panel in (entropy, q_error):
        for line in panel.lines:
            assert line.get_color() == colour[line.get_label()]


def test_loss_aggregate_uses_the_seeds_every_loss_finished(monkeypatch) -> None:
    pytest.importorskip("gymnasium")
    from benchmarks import rl_compare
    from benchmarks.rl_diagnose import aggregate_losses

    monkeypatch.setattr(rl_compare, "random_score", lambda game, episodes: 0.0)
    games = ("MinAtar/Breakout-v1", "MinAtar/Asterix-v1")
    records = _fake_runs(
        {
            ("MinAtar/Breakout-v1", "mse"): [2.0, 1.0, 9.0],
            ("MinAtar/Breakout-v1", "hl_gauss"): [3.0, 4.0],  # its third seed is unfinished
            ("MinAtar/Asterix-v1", "mse"): [2.0, 2.0, 9.0],
            ("MinAtar/Asterix-v1", "hl_gauss"): [1.0, 1.0, 1.0],
        }
    )
    out, lines = aggregate_losses(records, {"mse": "mse", "hl_gauss": "hl_gauss"}, games, True, 50)
    agg = out["MinAtar"]
    # two seeds: Breakout's hl_gauss beats both mse runs, Asterix's loses to both
    assert agg["poi_hl_gauss_vs_mse"]["area"][0] == pytest.approx(0.5)
    # normalised by the best run of the two seeds (4 on Breakout, 2 on Asterix), not by 9:
    # scores 0.75, 1, 0.5, 0.5, whose interquartile mean is that of the middle two
    assert agg["hl_gauss"]["iqm_area"][0] == pytest.approx(np.mean([0.5, 0.75]))
    assert any("2 games × 2 seeds" in line for line in lines)
