"""Documentation: every public name has a runnable example, and the Sphinx build is clean."""

from __future__ import annotations

import inspect
import subprocess
import sys
from pathlib import Path

import pytest

import hlgauss_torch
from hlgauss_torch import functional, support, transforms

ROOT = Path(__file__).resolve().parents[1]


def _public(module: object) -> list[tuple[str, object]]:
    out = []
    for name in module.__all__:  # type: ignore[attr-defined]
        obj = getattr(module, name)
        if inspect.isclass(obj) or inspect.isfunction(obj):
            out.append((f"{module.__name__}.{name}", obj))  # type: ignore[attr-defined]
    return out


def _modules() -> list[object]:
    mods: list[object] = [hlgauss_torch, functional, support, transforms]
    try:
        import hlgauss_torch.sb3 as sb3
    except ImportError:  # the sb3 extra is optional
        return mods
    return [*mods, sb3]


@pytest.mark.parametrize("module", _modules(), ids=lambda m: m.__name__)
def test_every_public_name_has_a_docstring_example(module: object) -> None:
    missing = [n for n, obj in _public(module) if ">>>" not in (inspect.getdoc(obj) or "")]
    assert not missing, f"public names without an Examples section: {missing}"


@pytest.mark.slow
def test_sphinx_build_has_no_warnings(tmp_path: Path) -> None:
    pytest.importorskip("sphinx")
    pytest.importorskip("myst_parser")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sphinx",
            "-W",
            "-q",
            "-b",
            "html",
            str(ROOT / "docs"),
            str(tmp_path / "html"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert (tmp_path / "html" / "api.html").exists()
