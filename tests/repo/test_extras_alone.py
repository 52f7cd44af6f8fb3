"""Each extra installed alone in a fresh virtual environment runs its documented entry points.

The environments see nothing of this one: each gets torch first (the version installed here),
then the wheel built from this checkout with one extra, from the package index, as a user
installs it. The core runs the README's plain-PyTorch snippets; ``[sb3]`` the README's SB3 and
DQN snippets and ``examples/05``; ``[zoo]`` the launcher's commands; ``[examples]`` the demo
and every example script. One environment per extra: torch is installed once and that
environment copied for each.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from _helpers import ROOT
from _snippets import readme_programs

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        importlib.util.find_spec("hatchling") is None, reason="needs hatchling (the dev extra)"
    ),
    pytest.mark.skipif(os.name == "nt", reason="POSIX virtual environment layout"),
]
TORCH = torch.__version__.split("+")[0]
INSTALL_TIMEOUT = 1200


def _run(cmd: list[str], *, timeout: float = 600, **kwargs: object) -> str:
    proc = subprocess.run(
        cmd, capture_output=True, text=True, timeout=timeout, check=False, **kwargs
    )  # type: ignore[call-overload]
    assert proc.returncode == 0, (
        f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    )
    return str(proc.stdout) + str(proc.stderr)


def _pip(python: Path, *args: str) -> None:
    _run([str(python), "-m", "pip", "install", "-q", *args], timeout=INSTALL_TIMEOUT)


@pytest.fixture(scope="session")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("extras-wheel")
    _run([sys.executable, "-m", "hatchling", "build", "-t", "wheel", "-d", str(out)], cwd=ROOT)
    (whl,) = out.glob("*.whl")
    return whl


@pytest.fixture(scope="session")
def torch_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv (its own pip, no outer site-packages) with only torch installed."""
    path = tmp_path_factory.mktemp("extras-venvs") / "torch"
    _run([sys.executable, "-m", "venv", str(path)])
    _pip(path / "bin" / "python", f"torch=={TORCH}")
    return path


def _venv_with(torch_venv: Path, wheel: Path, extra: str | None) -> Path:
    """A copy of ``torch_venv`` with the wheel and ``extra`` installed; its python."""
    path = torch_venv.with_name(extra or "core")
    # hard links: pip replaces files, never writes into them, so the copies stay apart
    shutil.copytree(torch_venv, path, symlinks=True, copy_function=_link_or_copy)
    python = path / "bin" / "python"
    _pip(python, f"{wheel}[{extra}]" if extra else str(wheel))
    return python


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


@pytest.fixture(scope="session")
def core(torch_venv: Path, wheel: Path) -> Path:
    return _venv_with(torch_venv, wheel, None)


@pytest.fixture(scope="session")
def sb3(torch_venv: Path, wheel: Path) -> Path:
    return _venv_with(torch_venv, wheel, "sb3")


@pytest.fixture(scope="session")
def zoo(torch_venv: Path, wheel: Path) -> Path:
    return _venv_with(torch_venv, wheel, "zoo")


@pytest.fixture(scope="session")
def examples(torch_venv: Path, wheel: Path) -> Path:
    return _venv_with(torch_venv, wheel, "examples")


def _runner(python: Path, cwd: Path) -> Callable[..., subprocess.CompletedProcess[str]]:
    """Runs ``python args...`` outside the checkout (so the installed copy is imported)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(OMP_NUM_THREADS="1", MPLBACKEND="Agg", HLGAUSS_QUICK="1", SDL_VIDEODRIVER="dummy")

    def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [str(python), *args], cwd=cwd, env=env, capture_output=True, text=True,
            timeout=timeout, check=False,
        )  # fmt: skip

    return run


def _ok(proc: subprocess.CompletedProcess[str]) -> str:
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{' '.join(proc.args)} failed:\n{out[-6000:]}"
    return out


def _run_programs(python: Path, tmp_path: Path, needs_sb3: bool) -> list[str]:
    run = _runner(python, tmp_path)
    names = []
    for i, program in enumerate(p for p in readme_programs() if p.needs_sb3 is needs_sb3):
        script = tmp_path / f"snippet_{i}.py"
        script.write_text(program.code)
        proc = run(str(script))
        assert proc.returncode == 0, f"{program.name} failed:\n{proc.stderr[-6000:]}"
        names.append(program.name)
    return names


HAS = "import importlib.util, sys; print(importlib.util.find_spec(sys.argv[1]) is not None)"


def test_core_alone_runs_the_readme_plain_pytorch_snippets(core: Path, tmp_path: Path) -> None:
    run = _runner(core, tmp_path)
    for module in ("stable_baselines3", "gymnasium"):
        assert _ok(run("-c", HAS, module)).strip() == "False", f"{module} came with the core"
    proc = run("-c", "import hlgauss_torch.sb3")
    assert proc.returncode != 0 and 'pip install "hlgauss-torch[sb3]"' in proc.stderr
    assert _run_programs(core, tmp_path, needs_sb3=False)


# one test per extra: under pytest-xdist each worker builds the environments of the tests it
# runs, so a test of its own keeps each environment built once


def test_sb3_alone_runs_the_readme_sb3_snippets_and_examples_05(sb3: Path, tmp_path: Path) -> None:
    run = _runner(sb3, tmp_path)
    assert _ok(run("-c", HAS, "rl_zoo3")).strip() == "False", "rl_zoo3 came with [sb3]"
    assert _run_programs(sb3, tmp_path, needs_sb3=True)
    out = _ok(run(str(ROOT / "examples" / "05_plain_pytorch_dqn.py"), "--learning-rate", "1e-3"))
    assert "hl_gauss at learning rate 0.001" in out, out
    # the launcher without [zoo]: the extra to install, not a traceback
    proc = run("-m", "hlgauss_torch.zoo", "train", "--algo", "hlgauss_dqn")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert 'pip install "hlgauss-torch[zoo]"' in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr


def test_zoo_alone_runs_every_launcher_command(zoo: Path, tmp_path: Path) -> None:
    run = _runner(zoo, tmp_path)
    out = _ok(run("-m", "hlgauss_torch.zoo", "--help"))
    assert "Traceback" not in out, out
    for command in ("train", "enjoy", "record_video", "plot_train", "plot_from_file", "all_plots"):
        assert command in out
        help_out = _ok(run("-m", "hlgauss_torch.zoo", command, "--help"))
        assert "usage:" in help_out and "Traceback" not in help_out, (command, help_out)

    common = ["--algo", "hlgauss_dqn", "--env", "CartPole-v1", "-f", "logs", "--seed", "0"]
    out = _ok(run(
        "-m", "hlgauss_torch.zoo", "train", *common, "-n", "400", "--eval-freq", "-1",
        "-params", "learning_starts:100", "train_freq:64", "gradient_steps:8",
    ))  # fmt: skip
    assert "hlgauss_dqn.yml" in out, out  # the shipped hyper-parameters
    assert (tmp_path / "logs" / "hlgauss_dqn" / "CartPole-v1_1" / "CartPole-v1.zip").is_file()
    out = _ok(run("-m", "hlgauss_torch.zoo", "enjoy", *common, "--no-render", "-n", "200"))
    assert "Mean reward" in out or "Episode Reward" in out, out
    _ok(run("-m", "hlgauss_torch.zoo", "record_video", *common, "-n", "50"))
    assert list((tmp_path / "logs").rglob("*.mp4")), "record_video wrote no video"
    _ok(run("-m", "hlgauss_torch.zoo", "plot_train", "-a", "hlgauss_dqn", "-e", "CartPole-v1",
            "-f", "logs", "-w", "5"))  # fmt: skip


def test_examples_alone_runs_the_demo_and_the_example_scripts(
    examples: Path, tmp_path: Path
) -> None:
    run = _runner(examples, tmp_path)
    out = _ok(run("-m", "hlgauss_torch.demo"))  # the README's quick start, HLGAUSS_QUICK=1
    assert "| loss | seeds |" in out, out  # its comparison table
    for script in sorted((ROOT / "examples").glob("[0-9]*.py")):
        _ok(run(str(script)))
