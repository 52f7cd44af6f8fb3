"""Loading the native kernels: broken or stale builds fall back to the baseline build, the
environment switches read words as well as digits, and ``info()`` says which path runs."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import hlgauss_torch
from hlgauss_torch import _backend, native
from hlgauss_torch.native import _loader
from hlgauss_torch.native._env import env_switch

PACKAGE = Path(hlgauss_torch.__file__).resolve().parent
INFO = "import json; from hlgauss_torch import native; print(json.dumps(native.info()))"

needs_kernels = pytest.mark.skipif(
    not native.available() and os.environ.get("HLGAUSS_REQUIRE_NATIVE") != "1",
    reason=f"native kernels not loaded: {native.info()['reason']}",
)


def _info(package_parent: Path | None = None, **env: str) -> dict[str, object]:
    """``native.info()`` in a fresh interpreter, importing the package from ``package_parent``."""
    environ = {k: v for k, v in os.environ.items() if not k.startswith("HLGAUSS_NATIVE")}
    if package_parent is not None:
        environ["PYTHONPATH"] = str(package_parent)
    proc = subprocess.run(
        [sys.executable, "-W", "error::RuntimeWarning", "-c", INFO],
        capture_output=True,
        text=True,
        env={**environ, **env},
        cwd=package_parent,
        check=False,
    )
    if proc.returncode != 0:
        return {"error": proc.stderr}
    info: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    return info


def _package_copy(tmp_path: Path) -> Path:
    """A copy of the installed package (with its kernels) that the test may break."""
    shutil.copytree(PACKAGE, tmp_path / "hlgauss_torch", ignore=shutil.ignore_patterns("*.pyc"))
    return tmp_path / "hlgauss_torch" / "native"


def _cpu_level() -> int:
    return int(_loader.library().hlg_cpu_level()) if native.available() else 0


@pytest.mark.parametrize(
    ("word", "expected"),
    [
        *((w, False) for w in ("0", "false", "False", "no", "off", " OFF ")),
        *((w, True) for w in ("1", "true", "Yes", "on")),
    ],
)
def test_switches_read_words_as_well_as_digits(
    monkeypatch: pytest.MonkeyPatch, word: str, expected: bool
) -> None:
    monkeypatch.setenv("HLGAUSS_NATIVE", word)
    assert env_switch("HLGAUSS_NATIVE") is expected
    monkeypatch.setenv("HLGAUSS_NATIVE", "")
    assert env_switch("HLGAUSS_NATIVE") is True  # empty: the default
    monkeypatch.setenv("HLGAUSS_NATIVE", "maybe")
    with pytest.warns(RuntimeWarning, match="HLGAUSS_NATIVE='maybe' is not one of"):
        assert env_switch("HLGAUSS_NATIVE") is True


def test_native_switch_off_as_a_word_keeps_the_kernels_unloaded() -> None:
    info = _info(HLGAUSS_NATIVE="off")
    assert info["available"] is False and info["path"] == "pytorch", info
    assert info["reason"] == "disabled by HLGAUSS_NATIVE=off", info
    assert "not loaded" in str(info["why"])


@needs_kernels
def test_level_switch_forces_the_baseline_build() -> None:
    info = _info(HLGAUSS_NATIVE_LEVEL="base")
    assert str(info["library"]).endswith("_kernels_base.so"), info
    assert info["path"] == "native"


@needs_kernels
@pytest.mark.parametrize("breakage", ["garbage", "stale"])
def test_unusable_optimised_builds_fall_back_to_the_baseline(tmp_path: Path, breakage: str) -> None:
    native_dir = _package_copy(tmp_path)
    for name in ("_kernels_v3.so", "_kernels_v4.so"):
        target = native_dir / name
        if breakage == "garbage":
            target.write_bytes(b"\x7fELF not really a shared library")
        else:  # a library of another ABI version
            src = tmp_path / "stale.c"
            src.write_text("int hlg_abi_version(void) { return 1; }\n")
            cc = shutil.which("cc") or shutil.which("gcc")
            if cc is None:
                pytest.skip("no C compiler to build a stale library")
            subprocess.run([cc, "-shared", "-fPIC", str(src), "-o", str(target)], check=True)
    info = _info(tmp_path)
    assert info["available"] is True and info["path"] == "native", info
    assert str(info["library"]).endswith("_kernels_base.so"), info
    if _cpu_level() >= 3:  # the CPU would have taken an optimised build
        reason = str(info["reason"])
        assert reason.startswith("loaded (") and "skipped" in reason, info
        expected = {"garbage": "", "stale": "stale build (ABI 1"}
        assert expected[breakage] in reason, info


def _cut(path: Path, how: str) -> None:
    """Truncates a build: to half its size, or to a few bytes past its ELF header's start."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if how == "truncated" else data[:20])


@needs_kernels
@pytest.mark.parametrize("how", ["truncated", "short"])
def test_truncated_optimised_builds_are_skipped_before_they_are_mapped(
    tmp_path: Path, how: str
) -> None:
    # mapping a truncated library and calling into it kills the interpreter with SIGBUS
    native_dir = _package_copy(tmp_path)
    for name in ("_kernels_v3.so", "_kernels_v4.so"):
        _cut(native_dir / name, how)
    call = "import torch; from hlgauss_torch import HLGaussLoss;"
    call += " print(float(HLGaussLoss(-1.0, 1.0, 51)(torch.zeros(4, 51), torch.zeros(4))))"
    environ = {k: v for k, v in os.environ.items() if not k.startswith("HLGAUSS")}
    environ["PYTHONPATH"] = str(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-c", f"{call}; {INFO}"],
        capture_output=True,
        text=True,
        env=environ,
        cwd=tmp_path,
        check=False,
    )
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])
    loss, line = proc.stdout.strip().splitlines()[-2:]
    assert float(loss) == pytest.approx(math.log(51), rel=1e-6)
    info = json.loads(line)
    assert info["path"] == "native" and str(info["library"]).endswith("_kernels_base.so"), info
    if _cpu_level() >= 3:  # the CPU would have taken an optimised build: each skip says why
        reason = str(info["reason"])
        expected = "truncated file" if how == "truncated" else "not a shared library"
        assert "_kernels_v3.so skipped: " + expected in reason, info


@needs_kernels
@pytest.mark.parametrize("how", ["truncated", "short"])
def test_truncated_baseline_build_leaves_the_pytorch_path_and_says_why(
    tmp_path: Path, how: str
) -> None:
    native_dir = _package_copy(tmp_path)
    _cut(native_dir / "_kernels_base.so", how)
    info = _info(tmp_path)
    assert info.get("path") == "pytorch", info
    assert str(info["reason"]).startswith("failed to load _kernels_base.so: "), info
    expected = "truncated file" if how == "truncated" else "not a shared library"
    assert expected in str(info["reason"]), info


@needs_kernels
def test_unusable_baseline_build_leaves_the_pytorch_path_and_says_why(tmp_path: Path) -> None:
    native_dir = _package_copy(tmp_path)
    (native_dir / "_kernels_base.so").write_bytes(b"garbage")
    info = _info(tmp_path)
    assert info["available"] is False and info["path"] == "pytorch", info
    assert str(info["reason"]).startswith("failed to load _kernels_base.so"), info


def test_pure_python_wheel_says_why_it_has_no_kernels(tmp_path: Path) -> None:
    native_dir = _package_copy(tmp_path)
    for so in native_dir.glob("*.so"):
        so.unlink()
    (native_dir / "_not_built.txt").write_text("not built when this wheel was made: because\n")
    info = _info(tmp_path)
    assert info["reason"] == "not built when this wheel was made: because", info
    assert info["path"] == "pytorch"


def test_info_says_which_path_runs_in_this_process() -> None:
    previous = _loader.enabled()
    with _backend.force(native=False):
        info = native.info()
        assert info["path"] == "pytorch" and info["enabled"] is False
        expected = "set_enabled(False)" if native.available() else "not loaded"
        assert expected in info["why"]
    assert native.info()["path"] == ("native" if native.available() and previous else "pytorch")
