"""Documentation: every public name has a runnable example, and the Sphinx build is clean."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest
from _helpers import ROOT

import hlgauss_torch
from hlgauss_torch import functional, support, transforms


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


#: the pages a newcomer installs from: each gives the same install block
INSTALL_PAGES = [ROOT / "README.md", ROOT / "docs" / "index.md", ROOT / "docs/guide/quickstart.md"]
USER_PAGES = [ROOT / "README.md", ROOT / "docs" / "index.md", *sorted(ROOT.glob("docs/guide/*.md"))]


def _install_block(page: Path) -> str:
    text = page.read_text()
    found = [b for b in text.split("```bash\n")[1:] if "pip install torch" in b.split("```")[0]]
    assert found, f"{page.relative_to(ROOT)} has no install block"
    return found[0].split("```")[0]


def test_every_install_page_gives_the_same_install_block() -> None:
    blocks = {page.relative_to(ROOT).as_posix(): _install_block(page) for page in INSTALL_PAGES}
    assert len(set(blocks.values())) == 1, blocks
    (block,) = set(blocks.values())
    # PyTorch's own instruction for its CPU build, then the package from a checkout
    assert "pip install torch --index-url https://download.pytorch.org/whl/cpu" in block
    assert 'pip install -e ".[sb3]"' in block


def test_no_page_installs_the_unpublished_name_from_the_index() -> None:
    # "hlgauss-torch" is not on the package index (a similar name there is another library)
    requirement = re.compile(r'pip install ("[^"]*"|\S+)')
    by_name = re.compile(r"hlgauss-torch(\[[\w,]+\])?")
    for page in USER_PAGES:
        for n, line in enumerate(page.read_text().splitlines(), 1):
            for token in requirement.findall(line):
                assert not by_name.fullmatch(token.strip('"`')), f"{page.name}:{n}: {line}"


def test_the_ci_torch_pin_appears_only_about_ci() -> None:
    for page in USER_PAGES:
        for paragraph in page.read_text().split("\n\n"):
            if "torch==" in paragraph:
                assert ".ci/run" in paragraph, f"{page.relative_to(ROOT)}: {paragraph}"
