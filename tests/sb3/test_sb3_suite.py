"""SB3's own DQN test cases, run against ``HLGaussDQN``.

The installed stable-baselines3 wheel has no tests; its sdist on PyPI does. The sdist of the
installed version is downloaded once (``pip download --no-binary :all:``) into
``$HLGAUSS_SB3_TESTS_DIR`` (default ``~/.cache/hlgauss-torch/sb3-tests``), and its ``tests/``
run in a separate pytest process with ``_sb3_suite_plugin``, which replaces ``DQN`` by
``HLGaussDQN`` and keeps the DQN cases. Without network access the test is skipped, unless
``HLGAUSS_REQUIRE_SB3_SUITE=1`` (set by ``.ci/run``), where it fails.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import pytest

sb3 = pytest.importorskip("stable_baselines3")

HERE = Path(__file__).resolve().parent
#: SB3 test cases whose parametrisation or code uses DQN, at stable-baselines3 2.9.2
MIN_DQN_CASES = 60


def _fail_or_skip(reason: str) -> None:
    if os.environ.get("HLGAUSS_REQUIRE_SB3_SUITE") == "1":
        pytest.fail(reason)
    pytest.skip(reason)


def sb3_sdist() -> Path:
    """The installed SB3 version's unpacked sdist (downloaded on first use)."""
    version = sb3.__version__
    cache = Path(
        os.environ.get(
            "HLGAUSS_SB3_TESTS_DIR", Path.home() / ".cache" / "hlgauss-torch" / "sb3-tests"
        )
    )
    root = cache / f"stable_baselines3-{version}"
    if (root / "tests").is_dir():
        return root
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as download:
        command = [
            sys.executable, "-m", "pip", "download", f"stable-baselines3=={version}",
            "--no-binary", ":all:", "--no-deps", "-d", download,
        ]  # fmt: skip
        result = subprocess.run(command, capture_output=True, text=True, timeout=300)
        archives = list(Path(download).glob("stable_baselines3-*.tar.gz"))
        if result.returncode != 0 or not archives:
            _fail_or_skip(
                f"could not download the sdist of stable-baselines3=={version} (SB3's tests): "
                f"{result.stderr.strip().splitlines()[-1:] or result.returncode}"
            )
        with tarfile.open(archives[0]) as archive:
            archive.extractall(download, filter="data")
        unpacked = Path(download) / f"stable_baselines3-{version}"
        if not (unpacked / "tests").is_dir():
            _fail_or_skip(f"the sdist of stable-baselines3=={version} has no tests/")
        unpacked.rename(root)  # atomic: a concurrent run finds all of it or nothing
    return root


@pytest.mark.slow
def test_sb3_dqn_cases_pass_with_hlgauss_dqn() -> None:
    pytest.importorskip("ale_py")  # SB3's test_utils.py imports it at module level
    root = sb3_sdist()
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join(filter(None, [str(HERE), os.environ.get("PYTHONPATH")])),
        OMP_NUM_THREADS="1",  # small networks; more threads only oversubscribe the runner
    )
    command = [
        sys.executable, "-m", "pytest", "tests", "-p", "_sb3_suite_plugin",
        "-p", "no:cacheprovider", "-q", "-rfE", "--rootdir", str(root),
    ]  # fmt: skip
    result = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True)
    tail = result.stdout[-6000:] + result.stderr[-2000:]
    assert result.returncode == 0, tail
    summary = re.search(r"(\d+) passed", result.stdout)
    assert summary and int(summary.group(1)) >= MIN_DQN_CASES, tail
    assert re.search(r"\d+ deselected", result.stdout), tail  # the other algorithms' cases
