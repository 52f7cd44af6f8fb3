"""The README's code runs as shown, and its titles' counts match the code they describe.

Every python block runs in a fresh interpreter with a small budget (``SMALL_BUDGETS`` in
``tests/repo/_snippets.py``); a block that shows a switch (``# was:``/``# new`` marks) also runs
as it was before the switch, and a title ``(N changed lines)`` is checked against the diff of
the two. The README's commands for ``examples/05`` run with a small ``--steps``.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from _snippets import (
    README,
    ROOT,
    before,
    blocks,
    changed_lines,
    code_lines,
    readme_programs,
    without_marks,
)

PYTHON_BLOCKS = blocks(README.read_text(), "python")
PROGRAMS = readme_programs()
EXAMPLE_COMMANDS = [
    line.strip()
    for block in blocks(README.read_text(), "bash")
    for line in block.code.splitlines()
    if line.strip().startswith("python examples/")
]


def test_the_readme_has_the_snippets_this_file_checks() -> None:
    titles = " | ".join(b.title for b in PYTHON_BLOCKS)
    assert any(b.changed_lines_in_title for b in PYTHON_BLOCKS), titles
    assert any(b.marks_a_switch for b in PYTHON_BLOCKS), titles
    assert EXAMPLE_COMMANDS, "no `python examples/...` command in the README"


@pytest.mark.parametrize("block", PYTHON_BLOCKS, ids=lambda b: f"line{b.line}")
def test_title_counts_match_the_code(block: object) -> None:
    from _snippets import Block

    assert isinstance(block, Block)
    changed = block.changed_lines_in_title
    if block.marks_a_switch:
        assert changed is not None, f"{block.title!r}: a switch's title gives its changed lines"
    if changed is not None:
        assert block.marks_a_switch, f"{block.title!r}: no `# was:`/`# new` marks to count"
        diff = changed_lines(before(block.code), without_marks(block.code))
        assert diff == changed, f"{block.title!r} says {changed}; the diff changes {diff} lines"
    lines = block.lines_in_title
    if lines is not None:
        assert code_lines(block.code) == lines, (block.title, code_lines(block.code))


def test_before_undoes_the_marks() -> None:
    code = (
        "from a import b  # was: import c as d\n"
        "x = f(1)  # new: a comment\n"
        "    y = g(x)  # was: h(x)\n"
        "z = y\n"
    )
    assert before(code) == "import c as d\n    y = h(x)\nz = y\n"
    assert without_marks(code) == "from a import b\nx = f(1)\n    y = g(x)\nz = y\n"
    assert changed_lines(before(code), without_marks(code)) == 3


def _env() -> dict[str, str]:
    return dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg", HLGAUSS_QUICK="1")


@pytest.mark.slow
@pytest.mark.parametrize("program", PROGRAMS, ids=lambda p: p.name)
def test_snippet_runs(program: object, tmp_path: Path) -> None:
    from _snippets import Program

    assert isinstance(program, Program)
    if program.needs_sb3:
        pytest.importorskip("stable_baselines3")
    script = tmp_path / "snippet.py"
    script.write_text(program.code)
    proc = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=_env(), capture_output=True,
        text=True, timeout=600, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, f"{program.name}:\n{program.code}\n{proc.stderr[-4000:]}"


@pytest.mark.slow
@pytest.mark.parametrize("command", EXAMPLE_COMMANDS)
def test_readme_example_command_runs(command: str) -> None:
    pytest.importorskip("gymnasium")
    args = shlex.split(command)[1:]
    if "--help" not in args:
        args += ["--steps", "400"]
    proc = subprocess.run(
        [sys.executable, *args], cwd=ROOT, env=_env(), capture_output=True, text=True,
        timeout=600, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, f"{command}:\n{proc.stderr[-4000:]}"
    assert proc.stdout.strip(), command
