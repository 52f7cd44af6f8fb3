"""The rl-zoo3 launcher (``python -m hlgauss_torch.zoo``) and its hyper-parameter files."""

from __future__ import annotations

import inspect
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from _helpers import ROOT

pytest.importorskip("stable_baselines3")
pytest.importorskip("yaml")

import yaml

from hlgauss_torch import zoo
from hlgauss_torch.sb3 import HLGaussDQN, cartpole_dqn_kwargs, minatar_dqn_kwargs

#: rl-zoo3 settings that are not constructor arguments (rl_zoo3.exp_manager)
ZOO_KEYS = {
    "n_timesteps", "n_envs", "env_wrapper", "frame_stack", "env_kwargs", "normalize",
    "normalize_kwargs", "callback", "vec_env_wrapper",
}  # fmt: skip
MINATAR_GAMES = ("Asterix", "Breakout", "Freeway", "Seaquest", "SpaceInvaders")


def load(algo: str) -> dict[str, Any]:
    with open(zoo.hyperparams_path(algo)) as f:
        return yaml.safe_load(f)


def as_kwargs(entry: dict[str, Any]) -> dict[str, Any]:
    """A yml entry as constructor keyword arguments, ``policy_kwargs`` evaluated as rl-zoo3 does."""
    kwargs = {k: v for k, v in entry.items() if k not in ZOO_KEYS | {"policy"}}
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"])
    return kwargs


@pytest.mark.parametrize("algo", sorted(zoo.ZOO_ALGOS))
def test_every_yml_entry_names_only_constructor_arguments(algo: str) -> None:
    from hlgauss_torch import sb3

    algorithm = getattr(sb3, zoo.ZOO_ALGOS[algo][0])
    accepted = set(inspect.signature(algorithm.__init__).parameters)
    for env_id, entry in load(algo).items():
        unknown = set(as_kwargs(entry)) - accepted
        assert not unknown, (env_id, unknown)
        if env_id != "minatar":  # the anchor the MinAtar entries share
            assert {"policy", "n_timesteps", "v_min", "v_max"} <= set(entry), env_id


def test_cartpole_yml_is_the_cartpole_recipe() -> None:
    entry = as_kwargs(load("hlgauss_dqn")["CartPole-v1"])
    assert entry == cartpole_dqn_kwargs()


def test_minatar_yml_is_the_minatar_recipe() -> None:
    hyperparams = load("hlgauss_dqn")
    for game in MINATAR_GAMES:
        entry = as_kwargs(hyperparams[f"MinAtar/{game}-v1"])
        assert entry == minatar_dqn_kwargs(), game
        assert hyperparams[f"MinAtar/{game}-v1"]["policy"] == "CnnPolicy"


def test_atari_yml_has_the_papers_appendix_b_values() -> None:
    entry = load("hlgauss_dqn")["atari"]
    kwargs = as_kwargs(entry)
    assert kwargs["policy_kwargs"] == dict(optimizer_kwargs=dict(eps=3.125e-4))
    expected = dict(
        learning_rate=2.5e-4, batch_size=32, buffer_size=1_000_000, learning_starts=20_000,
        target_update_interval=8000, train_freq=4, gamma=0.99, exploration_final_eps=0.01,
        v_min=-10.0, v_max=10.0, num_bins=51, sigma_ratio=0.75,
    )  # fmt: skip
    assert {k: kwargs[k] for k in expected} == expected
    assert kwargs["exploration_fraction"] * entry["n_timesteps"] == 250_000
    assert entry["n_timesteps"] * 4 == 200e6  # frames, with the AtariWrapper's frame skip
    assert entry["env_kwargs"]["repeat_action_probability"] == 0.25


def test_import_hlgauss_torch_does_not_import_rl_zoo3() -> None:
    code = "import sys, hlgauss_torch, hlgauss_torch.sb3; assert 'rl_zoo3' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_register_adds_our_algorithms_to_rl_zoo3() -> None:
    pytest.importorskip("rl_zoo3")
    from rl_zoo3 import ALGOS
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    zoo.register()
    assert ALGOS["hlgauss_dqn"] is HLGaussDQN
    assert HYPERPARAMS_SAMPLER["hlgauss_dqn"] is HYPERPARAMS_SAMPLER["dqn"]
    assert HYPERPARAMS_CONVERTER["hlgauss_ppo"] is HYPERPARAMS_CONVERTER["ppo"]
    assert ALGOS["hlgauss_sac"].__name__ == "HLGaussSAC"


def run_zoo(*args: str, cwd: Path) -> str:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, "-m", "hlgauss_torch.zoo", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout


@pytest.mark.slow
def test_launcher_trains_saves_reloads_and_enjoys(tmp_path: Path) -> None:
    pytest.importorskip("rl_zoo3")
    common = ["--algo", "hlgauss_dqn", "--env", "CartPole-v1", "-f", "logs", "--seed", "0"]
    out = run_zoo(
        "train", *common, "-n", "400", "--eval-freq", "-1",
        "-params", "learning_starts:100", "train_freq:64", "gradient_steps:8",
        cwd=tmp_path,
    )  # fmt: skip
    assert "hlgauss_dqn.yml" in out  # the shipped hyper-parameters, by default
    run_dir = tmp_path / "logs" / "hlgauss_dqn" / "CartPole-v1_1"
    assert (run_dir / "CartPole-v1.zip").is_file()
    config = (run_dir / "CartPole-v1" / "config.yml").read_text()
    saved = yaml.load(config, Loader=yaml.UnsafeLoader)  # rl-zoo3 writes an OrderedDict
    assert dict(saved)["v_max"] == 100.0  # rl-zoo3 saved our support with the run

    model = HLGaussDQN.load(run_dir / "CartPole-v1.zip")
    assert (model.v_min, model.v_max, model.num_bins) == (0.0, 100.0, 51)

    out = run_zoo("enjoy", *common, "--no-render", "-n", "200", "--deterministic", cwd=tmp_path)
    assert "Mean reward" in out or "Episode Reward" in out


def test_help_lists_the_commands_and_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    for flag in ("--help", "-h"):
        with pytest.raises(SystemExit) as e:
            zoo.main([flag])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert all(command in out for command in zoo.COMMANDS), out


def test_unknown_or_missing_command_exits_2_with_the_usage(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as e:
        zoo.main(["trian", "--algo", "hlgauss_dqn"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "unknown command 'trian'" in err and "usage:" in err
    with pytest.raises(SystemExit) as e:
        zoo.main([])
    assert e.value.code == 2


def test_a_module_rl_zoo3_needs_but_lacks_is_named_with_the_extra(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # rl-zoo3 imports requests and seaborn without declaring them
    real_import = zoo.importlib.import_module

    def import_module(name: str, *args: Any) -> Any:
        if name.startswith("rl_zoo3"):
            raise ModuleNotFoundError("No module named 'requests'", name="requests")
        return real_import(name, *args)

    monkeypatch.setattr(zoo.importlib, "import_module", import_module)
    with pytest.raises(SystemExit) as e:
        zoo.main(["train", "--algo", "hlgauss_dqn", "--env", "CartPole-v1"])
    message = str(e.value.code)
    assert "No module named 'requests'" in message, message
    assert 'pip install "hlgauss-torch[zoo]"' in message, message


def test_the_zoo_extra_declares_what_rl_zoo3_imports_undeclared() -> None:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    with open(ROOT / "pyproject.toml", "rb") as f:
        extra = tomllib.load(f)["project"]["optional-dependencies"]["zoo"]
    names = {req.split(">")[0].split("<")[0].split("=")[0].split("[")[0] for req in extra}
    assert {"requests", "seaborn", "scipy", "pygame", "rl_zoo3"} <= names, names
