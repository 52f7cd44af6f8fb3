"""The code blocks of a markdown page, and the code a block says it was changed from.

A block that shows a switch marks each line it changed: ``# was: OLD`` at the end of a line
gives the line before the switch (``OLD`` is the whole statement, or the right-hand side of
an assignment when ``OLD`` is an expression), and ``# new`` ends a line the switch added.
:func:`before` undoes those marks, so a test can run both versions and count the diff.
"""

from __future__ import annotations

import ast
import difflib
import re
from collections.abc import Callable
from dataclasses import dataclass

from _helpers import ROOT

_FENCE = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)
_HEADING = re.compile(r"^#+ +(.+?)\s*$", re.M)
_WAS = re.compile(r"\s+# was: (.+?)\s*$")
_NEW = re.compile(r"\s+# new\b.*$")
_CHANGED = re.compile(r"\((\d+) changed lines?\)")
_LINES = re.compile(r"\((\d+) lines?\)")


@dataclass(frozen=True)
class Block:
    """A fenced code block: its language, its code and the heading it sits under."""

    language: str
    code: str
    title: str
    line: int  # line of the page where the code starts (1-based)

    @property
    def changed_lines_in_title(self) -> int | None:
        """``N`` of a title ending ``(N changed lines)``, else None."""
        m = _CHANGED.search(self.title)
        return int(m.group(1)) if m else None

    @property
    def lines_in_title(self) -> int | None:
        """``N`` of a title ending ``(N lines)``, else None."""
        m = _LINES.search(self.title)
        return int(m.group(1)) if m else None

    @property
    def marks_a_switch(self) -> bool:
        """Whether any line carries a ``# was:`` or ``# new`` mark."""
        return any(_WAS.search(x) or _NEW.search(x) for x in self.code.splitlines())


def blocks(markdown: str, language: str | None = None) -> list[Block]:
    """The fenced code blocks of ``markdown`` (those of ``language`` only, if given)."""
    headings = [(m.start(), m.group(1)) for m in _HEADING.finditer(markdown)]
    out = []
    for m in _FENCE.finditer(markdown):
        if language is not None and m.group(1) != language:
            continue
        title = next((t for pos, t in reversed(headings) if pos < m.start()), "")
        line = markdown.count("\n", 0, m.start(2)) + 1
        out.append(Block(m.group(1), m.group(2), title, line))
    return out


def _is_expression(source: str) -> bool:
    try:
        ast.parse(source, mode="eval")
    except SyntaxError:
        return False
    return True


def before(code: str) -> str:
    """The code as it was before the switch that ``code``'s ``# was:``/``# new`` marks show."""
    out = []
    for line in code.splitlines():
        if _NEW.search(line):
            continue
        m = _WAS.search(line)
        if m is None:
            out.append(line)
            continue
        statement, old = line[: m.start()], m.group(1)
        indent = statement[: len(statement) - len(statement.lstrip())]
        node = ast.parse(statement.strip()).body[0]
        if isinstance(node, ast.Assign) and _is_expression(old):
            out.append(indent + statement.strip()[: node.value.col_offset] + old)
        else:
            out.append(indent + old)
    return "\n".join(out) + "\n"


def without_marks(code: str) -> str:
    """``code`` with the ``# was:``/``# new`` comments removed (what a diff tool would see)."""
    lines = [_NEW.sub("", _WAS.sub("", line)) for line in code.splitlines()]
    return "\n".join(lines) + "\n"


def changed_lines(old: str, new: str) -> int:
    """How many lines of ``new`` a line diff against ``old`` marks as changed or added."""
    diff = difflib.unified_diff(old.splitlines(), new.splitlines(), lineterm="", n=0)
    return sum(1 for x in diff if x.startswith("+") and not x.startswith("+++"))


def code_lines(code: str) -> int:
    """The non-blank lines of ``code``."""
    return sum(1 for x in code.splitlines() if x.strip())


README = ROOT / "README.md"

#: each README block's budget made small for the tests: heading -> (text, what runs instead);
#: every text must occur in its block, so a changed README fails here until this follows it
SMALL_BUDGETS: dict[str, list[tuple[str, str]]] = {
    "Plain PyTorch DQN": [("50_000, 10_000", "600, 150")],
    "Stable-Baselines3": [
        ("model.learn(50_000", "model.learn(600"),
        ("learning_starts=1000", "learning_starts=100"),
        ("n_eval_episodes=10", "n_eval_episodes=2"),
    ],
}
_SB3_IMPORTS = re.compile(r"^\s*(?:from|import) (?:stable_baselines3|gymnasium|hlgauss_torch\.sb3)")


@dataclass(frozen=True)
class Program:
    """A README block as a program a test runs: the block itself, or the code it was before."""

    name: str
    code: str
    needs_sb3: bool  # imports SB3 or gymnasium: needs the [sb3] extra


def _shrink(block: Block) -> Callable[[str], str]:
    replacements = [r for key, rs in SMALL_BUDGETS.items() if key in block.title for r in rs]
    for old, _ in replacements:
        if old not in block.code:
            raise AssertionError(
                f"README.md line {block.line} ({block.title!r}) no longer contains {old!r}: "
                "update SMALL_BUDGETS in tests/repo/_snippets.py"
            )

    def shrink(code: str) -> str:
        for old, new in replacements:
            code = code.replace(old, new)
        return code

    return shrink


def readme_programs() -> list[Program]:
    """Every python block of README.md with a small budget, and each switch's "before" code."""
    out = []
    for block in blocks(README.read_text(), "python"):
        shrink = _shrink(block)
        name = f"README line {block.line} ({block.title})"
        needs_sb3 = any(_SB3_IMPORTS.match(x) for x in block.code.splitlines())
        out.append(Program(name, shrink(block.code), needs_sb3))
        if block.marks_a_switch:
            out.append(Program(f"{name}, before the switch", shrink(before(block.code)), needs_sb3))
    return out
