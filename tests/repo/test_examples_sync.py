"""Each percent-format script in examples/ and its paired notebook hold the same cells."""

from __future__ import annotations

from pathlib import Path

import pytest
from _helpers import ROOT

jupytext = pytest.importorskip("jupytext")

EXAMPLES = ROOT / "examples"
SCRIPTS = sorted(EXAMPLES.glob("[0-9]*.py"))


def _cells(path: Path) -> list[tuple[str, str]]:
    nb = jupytext.read(path)
    return [(c.cell_type, c.source.strip()) for c in nb.cells]


def test_every_script_has_a_notebook() -> None:
    assert SCRIPTS, "no examples found"
    for script in SCRIPTS:
        assert script.with_suffix(".ipynb").exists(), f"{script.name} has no paired notebook"


@pytest.mark.parametrize("script", SCRIPTS, ids=[s.stem for s in SCRIPTS])
def test_script_and_notebook_in_sync(script: Path) -> None:
    notebook = script.with_suffix(".ipynb")
    assert _cells(script) == _cells(notebook), (
        f"{notebook.name} is out of sync with {script.name}: run "
        f"`jupytext --to ipynb --set-kernel python3 {script.relative_to(EXAMPLES.parent)}`"
    )
