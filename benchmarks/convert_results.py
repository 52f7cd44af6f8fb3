"""Moves each sweep's runs out of its summary into one runs file, and proves nothing is lost.

Summaries under ``results/`` used to embed every run (with its curves) beside the per-run JSON
files of ``results/<name>/raw/``. This script, for each sweep of ``SWEEPS``:

1. reads the old summary and the old per-run files from a git revision (``--old``, default
   ``HEAD``) and the per-run files on disk;
2. writes ``results/<name>/runs.jsonl.xz`` from every run (``RawStore.write_runs``; the rows
   carry the versions the old summary recorded);
3. checks that the runs file holds every old per-run file's record unchanged and every run the
   old summary embedded (counts, and each record compared as JSON text);
4. rebuilds the summary from the runs file alone (a results folder holding only runs files,
   as in a fresh clone), first from exactly the runs the old summary used, and checks that its
   summary sections equal the old ones; then from every run, and writes that summary, its
   table and figure in place of the old ones.

It stops at the first difference. ``--verify`` checks runs files already written against the
files they replaced (``--old``: the last revision that had them). Run:
``python -m benchmarks.convert_results [--old REV] [--sweeps NAME ...] [--check-only |
--verify]``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from benchmarks import _common
from benchmarks._common import RUNS_FILE, VERSION_KEYS, RawStore, encode_runs, read_runs

ROOT = Path(__file__).resolve().parents[1]
#: every sweep whose runs were stored twice, with the arguments that only summarise it
SWEEPS: dict[str, list[str]] = {
    "ablations": [],
    "noisy_targets": [],
    "nonstationarity": [],
    "rl_compare": ["--no-train"],
    "rl_diagnose": ["--no-train"],
    "rl_diagnose_cartpole": ["--no-train"],
    "rl_noise": ["--no-train"],
    "rl_scale": ["--no-train"],
    "rl_long": ["--no-train"],
}
#: the summary sections each sweep's numbers live in
SECTIONS = {"ablations": ("grid_rmse", "representation")}


def _text(x: Any) -> str:
    # NaN != NaN: records and summaries are compared as JSON text
    return json.dumps(x, sort_keys=True, separators=(",", ":"))


def git_files(rev: str, folder: str) -> dict[str, bytes]:
    """The files under ``folder`` at ``rev``, by path relative to it (one ``git`` call each)."""
    listing = subprocess.run(
        ["git", "ls-tree", "-r", "--format=%(objectname) %(path)", rev, folder],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    shas, paths = listing[0::2], listing[1::2]
    if not shas:
        return {}
    out = subprocess.run(
        ["git", "cat-file", "--batch"],
        cwd=ROOT,
        input="\n".join(shas).encode() + b"\n",
        capture_output=True,
        check=True,
    ).stdout
    files, pos = {}, 0
    for path in paths:
        header_end = out.index(b"\n", pos)
        size = int(out[pos:header_end].split()[2])
        files[path[len(folder) + 1 :]] = out[header_end + 1 : header_end + 1 + size]
        pos = header_end + 1 + size + 1
    return files


def old_files(rev: str, name: str) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """The old summary and the old per-run records (by key) of ``name`` at ``rev``."""
    summary = git_files(rev, "benchmarks/results").get(f"{name}.json")
    if summary is None:
        raise SystemExit(f"{name}: no results/{name}.json at {rev}")
    raw = git_files(rev, f"benchmarks/results/{name}/raw")
    records = {Path(p).stem: json.loads(b) for p, b in raw.items() if p.endswith(".json")}
    return json.loads(summary), records


@contextmanager
def fresh_results(rows: dict[str, list[dict[str, Any]]]) -> Iterator[Path]:
    """A results folder holding only the given runs files, as a fresh clone has."""
    saved = _common.RESULTS
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for name, sweep_rows in rows.items():
            (root / name).mkdir()
            (root / name / RUNS_FILE).write_bytes(encode_runs(sweep_rows))
        _common.RESULTS = root
        try:
            yield root
        finally:
            _common.RESULTS = saved


def summarise_fresh(name: str, rows: dict[str, list[dict[str, Any]]]) -> dict[str, Path]:
    """Runs ``name``'s summary from runs files alone; returns its outputs, copied out."""
    out = Path(tempfile.mkdtemp(prefix=f"{name}_summary_"))
    with fresh_results(rows) as root:
        importlib.import_module(f"benchmarks.{name}").main(SWEEPS[name])
        if (root / f"{name}_partial.json").exists():
            raise SystemExit(f"{name}: the summary was written as a partial one")
        files = {}
        for ext in (".json", ".md", ".png"):
            src = root / f"{name}{ext}"
            if src.exists():
                files[ext] = out / src.name
                shutil.copy(src, files[ext])
    return files


def same_numbers(name: str, old: dict[str, Any], new: dict[str, Any]) -> None:
    """Fails unless the summary sections of ``old`` and ``new`` are equal."""
    for section in SECTIONS.get(name, ("summary",)):
        if _text(old[section]) != _text(new[section]):
            raise SystemExit(f"{name}: the rebuilt '{section}' differs from the committed one")


def summarised_keys(old: dict[str, Any], records: dict[str, dict[str, Any]]) -> list[str]:
    """The keys of the runs an old summary embedded, found among ``records``.

    rl_compare's summary recomputes each run's area from its episodes (``auc``): that field
    is left out of the match, and the rebuilt summary, which recomputes it, checks it.
    """
    by_text: dict[str, str] = {}
    for key, rec in records.items():
        by_text.setdefault(_text({k: v for k, v in rec.items() if k != "auc"}), key)
    used = []
    for run in old["runs"]:
        found = by_text.get(_text({k: v for k, v in run.items() if k != "auc"}))
        if found is None:
            raise SystemExit(f"a run of the old summary is in no per-run file: {run}")
        used.append(found)
    if len(set(used)) != len(used):
        raise SystemExit("the old summary embeds a run twice")
    return used


def convert(name: str, rev: str, check_only: bool) -> str:
    """Converts and checks one sweep; returns a line for the report."""
    old, old_raw = old_files(rev, name)
    if not isinstance(old.get("runs"), list):
        raise SystemExit(f"{name}: results/{name}.json at {rev} embeds no runs; pick --old")
    store = RawStore(name, quick=False)
    on_disk = {p.stem: json.loads(p.read_text()) for p in store.dir.glob("*.json")}
    # the runs: every old per-run file, and any the cache on disk adds (runs not committed)
    for key, rec in old_raw.items():
        if key in on_disk and _text(on_disk[key]) != _text(rec):
            raise SystemExit(f"{name}: raw/{key}.json on disk differs from {rev}'s")
    records = dict(sorted((old_raw | on_disk).items(), key=lambda kv: kv[0] + ".json"))
    env = old["environment"]
    run_versions = {k: env[k] for k in VERSION_KEYS if k in env}
    rows = [{"key": k, "versions": run_versions, "record": r} for k, r in records.items()]
    used = set(summarised_keys(old, records))
    # the summary rebuilt from the runs file alone, on the old summary's runs, has its numbers
    subset = [row for row in rows if row["key"] in used]
    rebuilt = summarise_fresh(name, {name: subset})
    same_numbers(name, old, json.loads(rebuilt[".json"].read_text()))
    line = (
        f"{name}: {len(old_raw)} per-run files at {rev}, {len(on_disk)} on disk, "
        f"{len(old['runs'])} runs in the old summary -> {len(rows)} rows; summary rebuilt "
        f"from the runs file has the same numbers"
    )
    if check_only:
        return line
    if len(subset) != len(rows):
        rebuilt = summarise_fresh(name, {name: rows})
        line += f"; re-summarised with all {len(rows)} runs"
    store.runs_path.write_bytes(encode_runs(rows))
    for ext, path in rebuilt.items():
        shutil.copy(path, _common.RESULTS / f"{name}{ext}")
    if _text(read_runs(store.runs_path)) != _text(rows):
        raise SystemExit(f"{name}: the runs file does not read back as the runs written")
    return line


def verify(name: str, rev: str, numbers: bool = True) -> str:
    """Checks the runs file of ``name`` against the files it replaced, as they were at ``rev``.

    Every old per-run file's record is a row, unchanged; every run the old summary embedded
    is a row; with ``numbers``, the summary rebuilt from those rows alone has the old
    summary's numbers.
    """
    old, old_raw = old_files(rev, name)
    rows = read_runs(_common.RESULTS / name / RUNS_FILE)
    records = {row["key"]: row["record"] for row in rows}
    lost = [k for k, r in old_raw.items() if k not in records or _text(records[k]) != _text(r)]
    if lost:
        raise SystemExit(f"{name}: {len(lost)} runs of {rev} are not in the runs file: {lost[:3]}")
    used = set(summarised_keys(old, records))
    line = f"{name}: all {len(old_raw)} runs of {rev} and the {len(used)} it summarised are rows"
    if numbers:
        rebuilt = summarise_fresh(name, {name: [row for row in rows if row["key"] in used]})
        same_numbers(name, old, json.loads(rebuilt[".json"].read_text()))
        line += "; rebuilt from them, the summary has the same numbers"
    return line


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.convert_results``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--old", default="HEAD", help="the revision whose summaries embed the runs")
    ap.add_argument("--sweeps", nargs="*", default=list(SWEEPS), choices=list(SWEEPS))
    ap.add_argument("--check-only", action="store_true", help="check, write nothing")
    ap.add_argument(
        "--verify", action="store_true", help="check the runs files against the files of --old"
    )
    args = ap.parse_args(argv)
    if args.verify:
        lines = [verify(name, args.old) for name in args.sweeps]
    else:
        lines = [convert(name, args.old, args.check_only) for name in args.sweeps]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
