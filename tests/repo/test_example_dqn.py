"""examples/05_plain_pytorch_dqn.py's command line: every setting the README's advice names."""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType
from typing import Any

import pytest
from _helpers import ROOT

pytest.importorskip("gymnasium")

EXAMPLE = ROOT / "examples" / "05_plain_pytorch_dqn.py"


@pytest.fixture(scope="module")
def example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("example_05_plain_pytorch_dqn", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _configs_run(example: ModuleType, argv: list[str], monkeypatch: Any) -> list[Any]:
    seen: list[Any] = []

    def train(cfg: Any) -> dict[str, list[float]]:
        seen.append(cfg)
        return {"episode_returns": [10.0], "episode_end_steps": [cfg.total_steps]}

    monkeypatch.setattr(example, "train", train)
    example.main(argv)
    return seen


def test_flags_reach_the_config(example: ModuleType, monkeypatch: Any) -> None:
    argv = [
        "--loss", "hl_gauss", "mse", "--seeds", "3", "4", "--steps", "800",
        "--learning-rate", "1e-3", "--sigma-ratio", "2", "--padded", "--init-value", "0",
        "--v-min", "-1", "--v-max", "120", "--num-bins", "41", "--adam-eps", "1e-5",
    ]  # fmt: skip
    configs = _configs_run(example, argv, monkeypatch)
    assert [(c.loss, c.seed) for c in configs] == [
        ("hl_gauss", 3), ("hl_gauss", 4), ("mse", 3), ("mse", 4)
    ]  # fmt: skip
    for cfg in configs:
        assert (cfg.learning_rate, cfg.sigma_ratio, cfg.padded, cfg.init_value) == (
            1e-3, 2.0, True, 0.0
        )  # fmt: skip
        assert (cfg.v_min, cfg.v_max, cfg.num_bins, cfg.adam_eps) == (-1.0, 120.0, 41, 1e-5)
        assert (cfg.total_steps, cfg.learning_starts) == (800, 200)


def test_defaults_are_the_configs(example: ModuleType, monkeypatch: Any) -> None:
    (cfg,) = _configs_run(example, ["--loss", "mse", "--seed", "0"], monkeypatch)
    default = example.Config()
    for name in ("learning_rate", "adam_eps", "v_min", "v_max", "num_bins", "sigma_ratio"):
        assert getattr(cfg, name) == getattr(default, name), name
    assert cfg.padded is default.padded and cfg.init_value is default.init_value


def test_bad_steps_are_refused_by_name(example: ModuleType) -> None:
    with pytest.raises(SystemExit):
        example.parse_args(["--steps", "0"])


def test_area_is_the_mean_over_5k_step_windows(example: ModuleType) -> None:
    # windows (0, 5k], (5k, 10k], (10k, 15k]: means 15, carried 15, 40
    log = {"episode_returns": [10.0, 20.0, 40.0], "episode_end_steps": [1000, 4000, 12_000]}
    assert example.area(log, 15_000) == pytest.approx((15 + 15 + 40) / 3)
    # no episode ended in the first window: it counts 0
    assert example.area({"episode_returns": [9.0], "episode_end_steps": [7000]}, 10_000) == 4.5
