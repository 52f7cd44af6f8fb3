"""The distributions a user is served install and import: the sdist, the native wheel (with a
manylinux tag that auditwheel agrees with) and the pure-Python fallback wheel, each in a fresh
virtual environment that sees this environment's torch and numpy but not the source tree."""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from _helpers import ROOT

import hatch_build

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        importlib.util.find_spec("hatchling") is None, reason="needs hatchling (the dev extra)"
    ),
    pytest.mark.skipif(os.name == "nt", reason="POSIX virtual environment layout"),
]

IMPORT_CHECK = """
import json, sys
import torch
import hlgauss_torch
from hlgauss_torch import HLGaussLoss, native
assert hlgauss_torch.__file__.startswith(sys.prefix), hlgauss_torch.__file__
loss = HLGaussLoss(-1.0, 1.0, 11)(torch.zeros(4, 11), torch.zeros(4))
assert torch.isfinite(loss), loss
print(json.dumps(native.info()))
"""


def _run(cmd: list[str], **env: str) -> str:
    proc = subprocess.run(
        cmd, capture_output=True, text=True, env={**os.environ, **env}, check=False
    )
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def _build(out: Path, *targets: str, **env: str) -> list[Path]:
    args = [a for t in targets for a in ("-t", t)]
    _run([sys.executable, "-m", "hatchling", "build", *args, "-d", str(out)], **env)
    return sorted(out.iterdir())


def _fresh_venv(path: Path) -> Path:
    """A venv without pip whose site-packages also sees this one's (torch, numpy, hatchling)."""
    _run([sys.executable, "-m", "venv", "--without-pip", str(path)])
    python = path / "bin" / "python"
    purelib = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"])
    # a plain path line: this environment's .pth files (the editable install) are not read
    Path(purelib.strip(), "outer.pth").write_text(sysconfig.get_path("purelib") + "\n")
    return python


def _install_and_import(tmp: Path, dist: Path, **env: str) -> dict[str, object]:
    python = _fresh_venv(tmp / f"venv-{dist.name}")
    pip = [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps"]
    _run([*pip, "--no-index", "--no-build-isolation", str(dist)], **env)
    # run outside the checkout, so that the installed copy is the one imported
    proc = subprocess.run(
        [str(python), "-c", IMPORT_CHECK], capture_output=True, text=True, cwd=tmp, check=False
    )
    assert proc.returncode == 0, f"import from {dist.name} failed:\n{proc.stderr}"
    info: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    return info


def _check_manylinux(wheel: Path) -> None:
    tag = re.search(r"-py3-none-(manylinux_2_(\d+)_\w+)\.whl$", wheel.name)
    assert tag, f"{wheel.name} has no manylinux tag"
    auditwheel = shutil.which("auditwheel", path=str(Path(sys.executable).parent))
    if auditwheel is None:
        pytest.skip("auditwheel is not installed (the dev extra)")
    report = _run([auditwheel, "show", str(wheel)])
    needed = re.search(r'constrains the platform tag to "manylinux_2_(\d+)_', report)
    consistent = re.search(r'consistent\s+with the following platform tag:\s+"([^"]+)"', report)
    assert needed and consistent, report
    # the tag claims no older glibc than the kernels need
    assert int(tag.group(2)) >= int(needed.group(1)), report


def test_sdist_native_wheel_and_pure_wheel_install_and_import(tmp_path: Path) -> None:
    can_build = hatch_build.skip_reason() is None
    # the kernels must build where a compiler exists: a silent pure-Python fallback fails here
    require = {"HLGAUSS_REQUIRE_NATIVE": "1" if can_build else "0", "HLGAUSS_NO_NATIVE": "0"}
    dists = _build(tmp_path / "dist", "sdist", "wheel", **require)
    (sdist,) = [d for d in dists if d.name.endswith(".tar.gz")]
    (wheel,) = [d for d in dists if d.name.endswith(".whl")]
    (pure,) = _build(tmp_path / "pure", "wheel", HLGAUSS_NO_NATIVE="1")
    assert sdist.name.endswith(".tar.gz") and pure.name.endswith("-py3-none-any.whl")

    if can_build:
        assert not wheel.name.endswith("-any.whl"), wheel.name
        if sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
            _check_manylinux(wheel)
    for dist in (sdist, wheel):
        info = _install_and_import(tmp_path, dist, **require)
        assert info["available"] is can_build, info
        assert info["path"] == ("native" if can_build else "pytorch"), info
    info = _install_and_import(tmp_path, pure)
    assert info["available"] is False and info["path"] == "pytorch", info
    assert "HLGAUSS_NO_NATIVE=1" in str(info["reason"]), info


def _copy_checkout(dest: Path) -> Path:
    dest.mkdir()
    for name in ("pyproject.toml", "hatch_build.py", "README.md"):
        shutil.copy2(ROOT / name, dest / name)
    shutil.copytree(
        ROOT / "hlgauss_torch",
        dest / "hlgauss_torch",
        ignore=shutil.ignore_patterns("*.so", "*.so.tmp", "__pycache__", _NOT_BUILT),
    )
    return dest


_NOT_BUILT = hatch_build.NOT_BUILT_FILE


def _tree(path: Path) -> set[str]:
    return {str(p.relative_to(path)) for p in path.rglob("*")}


def test_wheel_builds_without_writing_to_the_checkout(tmp_path: Path) -> None:
    # so a read-only checkout builds the same wheel (the kernels compile in a temporary dir)
    if hatch_build.skip_reason() is not None:
        pytest.skip(f"no kernels here: {hatch_build.skip_reason()}")
    src = _copy_checkout(tmp_path / "src")
    before = _tree(src)
    read_only = os.geteuid() != 0  # root writes through read-only permissions
    if read_only:
        for path in (src, *src.rglob("*")):
            path.chmod(path.stat().st_mode & ~0o222)
    out = tmp_path / "dist"
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "hatchling", "build", "-t", "wheel", "-d", str(out)],
            capture_output=True,
            text=True,
            cwd=src,
            env={**os.environ, "HLGAUSS_REQUIRE_NATIVE": "1", "HLGAUSS_NO_NATIVE": "0"},
            check=False,
        )
    finally:
        if read_only:
            for path in (src, *src.rglob("*")):
                path.chmod(path.stat().st_mode | 0o200)
    assert proc.returncode == 0, proc.stderr
    assert _tree(src) == before
    (wheel,) = out.iterdir()
    assert not wheel.name.endswith("-any.whl"), wheel.name


def test_build_that_cannot_compile_fails_when_the_kernels_are_required(tmp_path: Path) -> None:
    src = _copy_checkout(tmp_path / "src")
    cmd = [sys.executable, "-m", "hatchling", "build", "-t", "wheel", "-d", str(tmp_path / "d")]
    env = {**os.environ, "CC": "false", "HLGAUSS_NO_NATIVE": "0"}  # a compiler that fails
    required = subprocess.run(
        cmd, capture_output=True, text=True, cwd=src, env={**env, "HLGAUSS_REQUIRE_NATIVE": "1"}
    )
    assert required.returncode != 0
    assert "HLGAUSS_REQUIRE_NATIVE=1" in required.stderr, required.stderr
    fallback = subprocess.run(
        cmd, capture_output=True, text=True, cwd=src, env={**env, "HLGAUSS_REQUIRE_NATIVE": "0"}
    )
    assert fallback.returncode == 0, fallback.stderr
    assert "NO NATIVE KERNELS" in fallback.stderr  # said loudly
    (wheel,) = (tmp_path / "d").iterdir()
    assert wheel.name.endswith("-py3-none-any.whl")


def test_boolean_build_switches_accept_words() -> None:
    os.environ.pop("HLGAUSS_TEST_FLAG", None)
    assert hatch_build.env_flag("HLGAUSS_TEST_FLAG") is False
    try:
        for word, expected in [("off", False), ("No", False), ("TRUE", True), ("1", True)]:
            os.environ["HLGAUSS_TEST_FLAG"] = word
            assert hatch_build.env_flag("HLGAUSS_TEST_FLAG") is expected
        os.environ["HLGAUSS_TEST_FLAG"] = "maybe"
        with pytest.raises(ValueError, match="HLGAUSS_TEST_FLAG='maybe'"):
            hatch_build.env_flag("HLGAUSS_TEST_FLAG")
    finally:
        del os.environ["HLGAUSS_TEST_FLAG"]
