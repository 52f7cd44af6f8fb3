"""The optional extra: a clear error without SB3, and the core package never imports it."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

MISSING = textwrap.dedent(
    """
    import sys
    sys.modules[{module!r}] = None  # makes `import {module}` raise ImportError
    import hlgauss_torch
    try:
        import hlgauss_torch.sb3
    except ImportError as e:
        print(str(e))
    else:
        raise SystemExit("no ImportError")
    """
)


@pytest.mark.parametrize("module", ["stable_baselines3", "gymnasium"])
def test_missing_dependency_says_what_to_install(module: str) -> None:
    out = subprocess.run(
        [sys.executable, "-c", MISSING.format(module=module)],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout
    assert 'pip install "hlgauss-torch[sb3]"' in out
    assert module in out


def test_core_package_does_not_import_sb3() -> None:
    code = (
        "import sys, hlgauss_torch; "
        "print('stable_baselines3' in sys.modules, 'gymnasium' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    ).stdout
    assert out.split() == ["False", "False"]
