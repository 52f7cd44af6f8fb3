"""Numbers written once: the results index and every generated part of the pages.

The pages (``README.md``, ``benchmarks/README.md``, ``docs/guide/*.md``) quote results through
generated parts, ``<!-- generated:SPEC -->...<!-- /generated -->``, which this script fills
from the summaries under ``results/``. ``SPEC`` is either

- ``SWEEP:KEY,KEY,...:FORMAT``: one value of ``results/SWEEP.json``, reached through the keys
  (a list index is a number) and written in ``FORMAT`` (``FORMATS``), e.g.
  ``rl_scale:summary,effects,MinAtar,hl_gauss_w1_vs_mse_w1,area:pct_ci`` -> ``+2 % [-4 %, +9 %]``;
- ``SWEEP:runs:VARIANT+VARIANT``: the number of runs the summary holds of those variants;
- the name of a block in ``BLOCKS`` (the README's table of what was measured), or
  ``table:SWEEP:HEADING[:N]``: table ``N`` (default the first) of the section of
  ``results/SWEEP.md`` whose heading starts with ``HEADING`` (``#``: before the first section).

It also writes ``results/INDEX.md`` (one row a results file: script, configuration hash,
commit, date, runs done of planned, status, the pages that cite it) and the README's figure,
``results/what_we_measured.png``.

Run: ``python -m benchmarks.report`` (writes) or ``python -m benchmarks.report --check``
(exits 1 naming each stale page, a stale index or figure, or a summary whose runs file changed
since it was written).
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
INDEX = RESULTS / "INDEX.md"
FIGURE = RESULTS / "what_we_measured.png"
MAX_BYTES = 3 * 1024 * 1024
MARK = re.compile(r"<!-- generated:(?P<spec>.+?) -->(?P<body>.*?)<!-- /generated -->", re.S)
#: results files whose question a later sweep answers instead, and which one
SUPERSEDED: dict[str, str] = {}


def pages() -> list[Path]:
    """The pages whose numbers come from the results."""
    guides = sorted((ROOT / "docs" / "guide").glob("*.md"))
    return [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *guides]


@functools.cache
def summary(name: str) -> dict[str, Any]:
    """``results/<name>.json``."""
    path = RESULTS / f"{name}.json"
    if not path.exists():
        raise KeyError(f"no results file results/{name}.json")
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def lookup(name: str, keys: Sequence[str]) -> Any:
    """The value of ``results/<name>.json`` at ``keys`` (a list index given as a number)."""
    value: Any = summary(name)
    for k in keys:
        try:
            value = value[int(k)] if isinstance(value, list) else value[k]
        except (KeyError, IndexError, ValueError):
            raise KeyError(f"results/{name}.json has no {','.join(keys)} (at {k!r})") from None
    return value


def pct(x: float) -> str:
    """A relative effect as a signed percentage: ``0.022 -> '+2 %'`` (``'0 %'`` once rounded)."""
    text = f"{100 * x:+.0f} %"
    return "0 %" if text in ("+0 %", "-0 %") else text


def _ci(fmt: Callable[[float], str]) -> Callable[[Any], str]:
    return lambda v: f"{fmt(v[0])} [{fmt(v[1])}, {fmt(v[2])}]"


#: how a value is written: an effect ``(estimate, low, high)`` as percentages, a probability
#: or an IQM with its interval, the estimate alone, a count
FORMATS: dict[str, Callable[[Any], str]] = {
    "pct_ci": _ci(pct),
    "pct": lambda v: pct(v[0] if isinstance(v, list) else v),
    "pct_abs": lambda v: f"{abs(100 * (v[0] if isinstance(v, list) else v)):.0f} %",
    "p_ci": _ci(lambda x: f"{x:.2f}"),
    "iqm_ci": _ci(lambda x: f"{x:.3f}"),
    "p": lambda v: f"{(v[0] if isinstance(v, list) else v):.2f}",
    "int": lambda v: str(int(v)),
}


def runs_of(name: str, variants: Sequence[str]) -> int:
    """How many runs of ``variants`` the summary of ``name`` holds, over its games."""
    per_game = lookup(name, ["summary", "per_game"])
    return sum(len(per_game[g][v]["area"]) for g in per_game for v in variants if v in per_game[g])


def value(spec: str) -> str:
    """The text of one inline generated part (see the module docstring)."""
    name, path, *fmt = spec.split(":")
    if path == "runs":
        return str(runs_of(name, fmt[0].split("+")))
    if len(fmt) != 1 or fmt[0] not in FORMATS:
        raise KeyError(f"{spec!r}: the format must be one of {sorted(FORMATS)}")
    return FORMATS[fmt[0]](lookup(name, path.split(",")))


# --- the README's table of what was measured ---------------------------------------------


@dataclass(frozen=True)
class Row:
    """One line of the README's table: a comparison, where it ran and its result."""

    setting: str
    budget: str
    sweep: str
    #: keys of the result in the sweep's summary: an effect ``(estimate, low, high)`` on the
    #: area, or a probability of improvement
    keys: tuple[str, ...]
    what: str
    #: the variants whose fewest seeds a game the seeds column reports
    variants: tuple[str, ...]
    probability: bool = False


MEASURED = (
    Row(
        "CartPole, rl-zoo3's DQN settings, every loss alike",
        "50k steps",
        "rl_compare",
        ("summary", "aggregate", "CartPole", "poi_hl_gauss_vs_mse", "auc"),
        "P(HL-Gauss > MSE), area",
        (),
        probability=True,
    ),
    Row(
        "MinAtar (4 games), one schedule for every loss (Adam 2.5e-4)",
        "50k steps",
        "rl_compare",
        ("summary", "aggregate", "MinAtar", "poi_hl_gauss_vs_mse", "auc"),
        "P(HL-Gauss > MSE), area",
        (),
        probability=True,
    ),
    Row(
        "MinAtar (2 games), each loss at its best rate (HL-Gauss 3e-3, MSE 1e-3)",
        "50k steps",
        "rl_scale",
        ("summary", "effects", "MinAtar", "hl_gauss_w1_vs_mse_w1", "area"),
        "HL-Gauss's area against MSE's",
        ("hl_gauss_w1", "mse_w1"),
    ),
    Row(
        "MinAtar (2 games), MSE on the categorical head (`mse_categorical`) vs MSE, both at 1e-3",
        "50k steps",
        "rl_diagnose",
        ("summary", "effects", "MinAtar", "mse_categorical_lr1e-3_vs_mse_lr1e-3", "area"),
        "its area against MSE's",
        ("mse_categorical_lr1e-3", "mse_lr1e-3"),
    ),
    Row(
        "MinAtar CNN 4x wider, HL-Gauss (3e-3)",
        "50k steps",
        "rl_scale",
        ("summary", "effects", "MinAtar", "hl_gauss_w4_vs_hl_gauss_w1", "area"),
        "area against 1x",
        ("hl_gauss_w4", "hl_gauss_w1"),
    ),
    Row(
        "MinAtar CNN 4x wider, MSE (1e-3)",
        "50k steps",
        "rl_scale",
        ("summary", "effects", "MinAtar", "mse_w4_vs_mse_w1", "area"),
        "area against 1x",
        ("mse_w4", "mse_w1"),
    ),
    Row(
        "reward noise of spread 1, CartPole",
        "50k steps",
        "rl_noise",
        ("summary", "effects", "classic control", "hl_gauss_noise1_vs_mse_noise1", "area"),
        "HL-Gauss's area against MSE's",
        ("hl_gauss_noise1", "mse_noise1"),
    ),
    Row(
        "reward noise of spread 1, MinAtar (2 games)",
        "50k steps",
        "rl_noise",
        ("summary", "effects", "MinAtar", "hl_gauss_noise1_vs_mse_noise1", "area"),
        "HL-Gauss's area against MSE's",
        ("hl_gauss_noise1", "mse_noise1"),
    ),
    Row(
        "single-file CartPole DQN (`examples/05`), each loss at its best rate (1e-3 both)",
        "50k steps",
        "cartpole_settle",
        ("summary", "hl_gauss_vs_mse", "area"),
        "HL-Gauss's area against MSE's",
        (),
    ),
    Row(
        "MinAtar (4 games), the shipped recipes (HL-Gauss 3e-3, MSE 1e-3)",
        "250k steps",
        "rl_long",
        ("summary", "aggregate", "MinAtar", "poi_hl_gauss_vs_mse", "area"),
        "P(HL-Gauss > MSE), area",
        ("hl_gauss", "mse"),
        probability=True,
    ),
    Row(
        "MinAtar (4 games), both at Adam 1e-3 (the long-run rule: not yet bracketed)",
        "250k steps",
        "rl_long_rule",
        ("summary", "p_area"),
        "P(HL-Gauss > MSE), area",
        (),
        probability=True,
    ),
)


def seeds_of(row: Row) -> int:
    """The fewest seeds a game behind a row's result."""
    if not row.variants:
        return int(lookup(row.sweep, ["config", "seeds"]))
    per_game = lookup(row.sweep, ["summary", "per_game"])
    return min(len(per_game[g][v]["area"]) for g in per_game for v in row.variants)


def result_of(row: Row) -> str:
    est = lookup(row.sweep, row.keys)
    n = seeds_of(row)
    if row.probability:
        return f"{row.what} {FORMATS['p_ci'](est)}"
    if n < 3:  # the sweeps give no interval with fewer than 3 seeds a side
        return f"{row.what} {pct(est[0])} (no interval yet)"
    return f"{row.what} {FORMATS['pct_ci'](est)}"


def measured_table() -> str:
    lines = [
        "| setting | budget | seeds a game | result (95 % CI) | details |",
        "|---|---|---:|---|---|",
    ]
    for row in MEASURED:
        link = f"[`{row.sweep}`](benchmarks/results/{row.sweep}.md)"
        lines.append(
            f"| {row.setting} | {row.budget} | {seeds_of(row)} | {result_of(row)} | {link} |"
        )
    return "\n".join(lines)


def figure_data() -> str:
    """A hash of what the README's figure shows: each row's label, result and seeds."""
    data = [(r.setting, r.budget, lookup(r.sweep, r.keys), seeds_of(r)) for r in MEASURED]
    return hashlib.sha256(json.dumps(data).encode()).hexdigest()


def png_text(path: Path) -> dict[str, str]:
    """The ``tEXt`` entries of a PNG file (where matplotlib writes its metadata)."""
    data, out, pos = path.read_bytes(), {}, 8
    while pos < len(data):
        size = int.from_bytes(data[pos : pos + 4], "big")
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + size]
        if kind == b"tEXt":
            key, _, text = body.partition(b"\0")
            out[key.decode("latin-1")] = text.decode("latin-1")
        pos += 12 + size
    return out


def measured_figure(path: Path = FIGURE) -> None:
    """The README's figure: every row of the table with its interval.

    The PNG's ``Description`` holds :func:`figure_data`, so that a stale figure is found
    without comparing pixels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [[r for r in MEASURED if r.probability], [r for r in MEASURED if not r.probability]]
    fig, axes = plt.subplots(
        2, 1, figsize=(9.5, 5.2), gridspec_kw={"height_ratios": [len(g) for g in groups]}
    )
    for ax, rows, ref, label in zip(
        axes, groups, (0.5, 0.0), ("P(HL-Gauss > MSE) on the area", "relative effect on the area")
    ):
        for i, row in enumerate(rows):
            est, lo, hi = lookup(row.sweep, row.keys)
            scale = 1 if row.probability else 100
            has_ci = row.probability or seeds_of(row) >= 3
            xerr = [[scale * (est - lo)], [scale * (hi - est)]] if has_ci else None
            ax.errorbar(scale * est, i, xerr=xerr, fmt="o", color="C0", capsize=3)
        ax.axvline(scale * ref, color="grey", lw=0.8, ls="--")
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels([f"{r.setting} ({r.budget})".replace("`", "") for r in rows], fontsize=7)
        if rows[0].probability:
            ax.set_xlim(0, 1)
        ax.invert_yaxis()
        ax.set_xlabel(label + ("" if ref else " (%)"), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100, metadata={"Software": None, "Description": figure_data()})
    plt.close(fig)


BLOCKS: dict[str, Callable[[], str]] = {"what-we-measured": measured_table}


def results_table(name: str, heading: str, index: int = 0) -> str:
    """Table ``index`` of the section of ``results/<name>.md`` whose heading starts with
    ``heading`` (``#`` for the part before the first ``##`` section), as it is there."""
    sections: dict[str, list[str]] = {"#": []}
    current = "#"
    for line in (RESULTS / f"{name}.md").read_text().splitlines():
        if line.startswith("## "):
            current = line[3:]
            sections[current] = []
        else:
            sections[current].append(line)
    found = [body for title, body in sections.items() if title.startswith(heading)]
    if not found:
        raise KeyError(f"results/{name}.md has no section '{heading}'")
    tables: list[list[str]] = []
    for line in found[0]:
        if line.startswith("|"):
            if not tables or not tables[-1] or not tables[-1][-1].startswith("|"):
                tables.append([])
            tables[-1].append(line)
        elif tables and tables[-1]:
            tables.append([])
    tables = [t for t in tables if t]
    if index >= len(tables):
        raise KeyError(f"results/{name}.md, section '{heading}', has no table {index}")
    return "\n".join(tables[index])


def block(spec: str) -> str | None:
    """The text of a block generated part, or None when ``spec`` names a value."""
    if spec in BLOCKS:
        return BLOCKS[spec]()
    if spec.startswith("table:"):
        _, name, *rest = spec.split(":")
        index = int(rest.pop()) if rest[-1].isdigit() else 0
        return results_table(name, ":".join(rest), index)
    return None


def fill(text: str) -> str:
    """``text`` with every generated part rewritten from the results."""

    def sub(m: re.Match[str]) -> str:
        spec = m["spec"].strip()
        text = block(spec)
        body = value(spec) if text is None else f"\n{text}\n"
        return f"<!-- generated:{spec} -->{body}<!-- /generated -->"

    return MARK.sub(sub, text)


# --- the index ---------------------------------------------------------------------------


def cited_by(name: str) -> list[str]:
    """The pages that link to, name or quote (a generated part) the results of ``name``."""
    pattern = re.compile(
        rf"(?<!\w){re.escape(name)}(?=\.(?:py|md|json|png)\b|/)|generated:{re.escape(name)}:"
    )
    return [p.relative_to(ROOT).as_posix() for p in pages() if pattern.search(p.read_text())]


def config_hash(payload: dict[str, Any]) -> str:
    """A short hash of what a results file was asked to run (its ``config``)."""
    text = json.dumps(payload.get("config", payload.get("meta", {})), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def status(name: str, payload: dict[str, Any]) -> tuple[str, str]:
    """``(runs done of planned, complete | partial | superseded)`` of one results file."""
    plan = payload.get("plan")
    runs = payload.get("runs")
    if plan:
        done = f"{plan['done']} of {plan['planned']}"
        state = "complete" if plan["done"] >= plan["planned"] else "partial"
    else:
        count = len(runs) if isinstance(runs, list) else None
        done = f"{count} (in the summary)" if count is not None else "—"
        state = "complete"
    if name in SUPERSEDED:
        state = f"superseded by {SUPERSEDED[name]}"
    return done, state


def results_files() -> list[str]:
    """The names of the committed results (``results/<name>.json``, no quick or partial)."""
    return sorted(
        p.stem
        for p in RESULTS.glob("*.json")
        if not p.stem.endswith(("_quick", "_partial")) and "_partial_" not in p.stem
    )


def index() -> str:
    lines = [
        "# Results index",
        "",
        "Generated by `python -m benchmarks.report` from the summaries in this folder; "
        "`tests/benchmarks/test_results_data.py` fails when it is stale. One row a results "
        "file: the script that wrote it, a hash of its configuration, the commit and date it was "
        "written at, the runs it holds of those it plans, and the pages that cite it. A "
        "sweep's runs are in `<name>/runs.jsonl.xz` (one JSON row a run: key, versions, "
        "record); `<name>.json` holds the aggregates and that file's sha256.",
        "",
        "| results | script | config | commit | date | runs done | status | cited by |",
        "|---|---|---|---|---|---:|---|---|",
    ]
    for name in results_files():
        payload = summary(name)
        env = payload.get("environment") or payload.get("meta", {}).get("environment") or {}
        script = payload.get("script", f"benchmarks/{name}.py")
        if not (ROOT / script).exists():
            script = "—"
        done, state = status(name, payload)
        cites = ", ".join(f"`{c}`" for c in cited_by(name)) or "—"
        lines.append(
            f"| [`{name}`]({name}.md) | `{script}` | `{config_hash(payload)}` | "
            f"{payload.get('commit') or '—'} | {str(env.get('date', '—'))[:10]} | {done} | "
            f"{state} | {cites} |"
        )
    return "\n".join(lines) + "\n"


# --- checks ------------------------------------------------------------------------------


def problems() -> list[str]:
    """Everything stale or out of bounds: pages, the index, runs files and file sizes."""
    out = []
    for page in pages():
        text = page.read_text()
        if fill(text) != text:
            out.append(f"{page.relative_to(ROOT)}: a generated part is stale")
    if not INDEX.exists() or INDEX.read_text() != index():
        out.append(f"{INDEX.relative_to(ROOT)} is stale")
    if not FIGURE.exists() or png_text(FIGURE).get("Description") != figure_data():
        out.append(f"{FIGURE.name} is stale")
    for name in results_files():
        runs = summary(name).get("runs")
        if isinstance(runs, dict) and "file" in runs:
            path = RESULTS / runs["file"]
            sha = hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None
            if sha != runs["sha256"]:
                out.append(
                    f"results/{name}.json was summarised from another {runs['file']}: "
                    f"rebuild it with `{summary(name).get('command', 'its script')}`"
                )
    for path in RESULTS.rglob("*"):
        if path.is_file() and "raw" not in path.parts and path.stat().st_size > MAX_BYTES:
            out.append(f"{path.relative_to(ROOT)} is over 3 MB")
    return out


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.report [--check]``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="only report what is stale")
    args = ap.parse_args(argv)
    if not args.check:
        for page in pages():
            text = page.read_text()
            if fill(text) != text:
                page.write_text(fill(text))
        INDEX.write_text(index())
        measured_figure()
    found = problems()
    print("\n".join(found) or "all generated parts, the index and the runs files are current")
    sys.exit(1 if found else 0)


if __name__ == "__main__":
    main()
