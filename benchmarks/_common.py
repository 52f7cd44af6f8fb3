"""Shared plumbing for the evidence scripts: quick mode, resumable raw results, metadata."""

from __future__ import annotations

import hashlib
import json
import lzma
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

RESULTS = Path(__file__).parent / "results"
T = TypeVar("T")


#: the width, in environment steps, of the windows a learning curve is averaged over
WINDOW = 5_000


def quick_mode(argv_quick: bool = False) -> bool:
    """True with ``--quick`` or ``HLGAUSS_QUICK=1``: budgets shrink to a smoke test."""
    return argv_quick or os.environ.get("HLGAUSS_QUICK", "") not in ("", "0")


def environment() -> dict[str, Any]:
    """Versions and machine information recorded beside every result."""
    import numpy as np

    info: dict[str, Any] = {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "numpy": np.__version__,
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    try:
        info["loadavg"] = os.getloadavg()
    except OSError:  # pragma: no cover
        pass
    for mod in ("stable_baselines3", "gymnasium", "minatar", "sklearn"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:
            pass
    import hlgauss_torch

    info["hlgauss_torch"] = hlgauss_torch.__version__
    return info


#: the compressed runs file of a sweep, beside its per-run cache: ``results/<name>/runs.jsonl.xz``
#: (xz rather than gzip: markedly smaller on these runs, so that the largest sweep stays under 3 MB)
RUNS_FILE = "runs.jsonl.xz"
#: the ``environment()`` fields that say which software made a run (not when or how loaded)
VERSION_KEYS = (
    "python",
    "torch",
    "numpy",
    "platform",
    "stable_baselines3",
    "gymnasium",
    "minatar",
    "sklearn",
    "hlgauss_torch",
)


def versions() -> dict[str, Any]:
    """The software versions of ``environment()``, recorded with each run in a runs file."""
    env = environment()
    return {k: env[k] for k in VERSION_KEYS if k in env}


def _canonical(record: dict[str, Any]) -> str:
    # NaN != NaN, so records are compared by their JSON text (key order included)
    return json.dumps(record, separators=(",", ":"))


def _filename_order(key: str) -> str:
    # the order the per-run files were always read in (``sorted(glob("*.json"))``): the
    # bootstrap draws follow the record order, so the summaries depend on it
    return key + ".json"


class RawStore:
    """A sweep's finished runs: a per-run JSON cache and one compressed runs file.

    Each finished unit of work is saved at once as ``results/<name>/raw/<key>.json`` (a
    killed run loses at most the unit it was in); that folder is a local cache, not part of
    the repository. ``write_runs()`` gathers every run into ``results/<name>/runs.jsonl.xz``
    (xz-compressed JSON lines, one ``{"key", "versions", "record"}`` row a run, in key
    order, byte-for-byte the same for the same runs), the file the repository keeps. Reading
    merges the two: a run in the cache replaces the runs file's row of the same key, so runs
    copied into ``raw/`` are summarised with the rest, and a fresh clone (no cache) reads the
    runs file alone.
    """

    def __init__(self, name: str, quick: bool) -> None:
        self.name = name + ("_quick" if quick else "")
        self.root = RESULTS / self.name
        self.dir = self.root / "raw"
        self.runs_path = self.root / RUNS_FILE
        self.dir.mkdir(parents=True, exist_ok=True)
        self._rows: dict[str, dict[str, Any]] | None = None

    def path(self, key: str) -> Path:
        return self.dir / f"{key}.json"

    def has(self, key: str) -> bool:
        return self.path(key).exists() or key in self.rows()

    def save(self, key: str, record: dict[str, Any]) -> None:
        tmp = self.path(key).with_suffix(".tmp")
        tmp.write_text(json.dumps(record))
        tmp.replace(self.path(key))

    def rows(self) -> dict[str, dict[str, Any]]:
        """The runs file's rows by key (empty when there is none yet)."""
        if self._rows is None:
            self._rows = {row["key"]: row for row in read_runs(self.runs_path)}
        return self._rows

    def items(self) -> list[tuple[str, dict[str, Any]]]:
        """Every run as ``(key, record)``: the runs file's, replaced or added to by the cache's."""
        merged = {k: row["record"] for k, row in self.rows().items()}
        for p in self.dir.glob("*.json"):
            merged[p.stem] = json.loads(p.read_text())
        return sorted(merged.items(), key=lambda kv: _filename_order(kv[0]))

    def load_all(self) -> list[dict[str, Any]]:
        return [record for _, record in self.items()]

    def write_runs(self, run_versions: dict[str, Any] | None = None) -> dict[str, Any]:
        """Writes every run into the runs file; returns its path, sha256 and row count.

        A row keeps the versions it was first written with while its record is unchanged;
        a new or changed run gets ``run_versions`` (default: this process's ``versions()``).
        The file is only rewritten when its content changes.
        """
        old = self.rows()
        fresh: dict[str, Any] | None = None
        rows = []
        for key, record in self.items():
            prev = old.get(key)
            if prev is not None and _canonical(prev["record"]) == _canonical(record):
                rows.append(prev)
                continue
            if run_versions is None and fresh is None:
                fresh = versions()
            rows.append({"key": key, "versions": run_versions or fresh, "record": record})
        # compressing takes seconds: only when the rows changed
        if [*old.values()] == rows and self.runs_path.exists():
            data = self.runs_path.read_bytes()
        else:
            data = encode_runs(rows)
            tmp = self.runs_path.with_suffix(".tmp")
            tmp.write_bytes(data)
            tmp.replace(self.runs_path)
        self._rows = {row["key"]: row for row in rows}
        return {
            "file": self.runs_path.relative_to(RESULTS).as_posix(),
            "sha256": hashlib.sha256(data).hexdigest(),
            "rows": len(rows),
        }


def _runs_text(rows: list[dict[str, Any]]) -> str:
    return "".join(json.dumps(row, separators=(",", ":")) + "\n" for row in rows)


def encode_runs(rows: list[dict[str, Any]]) -> bytes:
    """Rows as xz-compressed JSON lines (no timestamp: the same rows, the same bytes)."""
    return lzma.compress(_runs_text(rows).encode(), preset=6)


def read_runs(path: Path) -> list[dict[str, Any]]:
    """The rows of a runs file (``[]`` when it does not exist)."""
    if not path.exists():
        return []
    with lzma.open(path, "rt") as f:
        return [json.loads(line) for line in f if line.strip()]


def run_pool(
    store: RawStore,
    fn: Callable[[Any], tuple[str, dict[str, Any]]],
    jobs: list[Any],
    workers: int,
    desc: str,
) -> None:
    """Runs ``fn`` over ``jobs`` in ``workers`` fresh processes, saving each ``(key, record)``.

    Processes are spawned (no state inherited) and run one job each, so every run starts
    from the same interpreter state; each finished run is saved as it arrives.
    """
    if not jobs:
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers, maxtasksperchild=1) as pool:
        for key, rec in progress(pool.imap_unordered(fn, jobs), total=len(jobs), desc=desc):
            store.save(key, rec)


def progress(items: Iterable[T], total: int | None = None, desc: str = "") -> Iterator[T]:
    """tqdm progress bar when installed, plain iteration otherwise."""
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        yield from items
        return
    yield from tqdm(items, total=total, desc=desc)


def git_commit() -> str | None:
    """The checked-out commit (short hash) the results are made with, if in a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short=10", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip() or None


def partial_stem(name: str, quick: bool) -> Path:
    """Where a summary of a subset of a sweep goes: beside the full one, never over it."""
    return RESULTS / (name + "_partial" + ("_quick" if quick else ""))


def write_outputs(
    name: str,
    quick: bool,
    payload: dict[str, Any],
    table_md: str,
    store: RawStore | None = None,
    *,
    complete: bool = True,
    command: str | None = None,
) -> Path:
    """Writes ``results/<name>.{json,md}`` (with a ``_quick`` suffix in quick mode).

    With ``store``, the runs are kept once, in the store's runs file: ``payload["runs"]`` (the
    records summarised) is replaced by the runs file's path, sha256 and row count and the
    number of runs summarised. ``complete=False`` says the invocation summarised a subset of
    the sweep (fewer seeds, some variants): the files go to ``results/<name>_partial.*``
    instead, so that a complete summary is never replaced by a partial one, and the message
    names ``command``, the invocation that rebuilds the complete one.
    """
    if store is not None:
        summarised = len(payload.get("runs") or ())
        payload["runs"] = store.write_runs() | {"summarised": summarised}
    payload.setdefault("commit", git_commit())
    stem = RESULTS / (name + ("_quick" if quick else ""))
    if not complete:
        stem = partial_stem(name, quick)
        print(
            f"A subset of {name} was summarised: written to {stem.name}.{{json,md}}; the "
            f"complete summary ({name}.json) is rebuilt by `{command or 'the full command'}`."
        )
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(payload, indent=1) + "\n")
    stem.with_suffix(".md").write_text(table_md)
    return stem


def cpu_peak_bytes(step: Callable[[], None]) -> int:
    """Peak bytes that torch's CPU allocator adds during one call of ``step``.

    ``tracemalloc`` does not see torch's allocations, so ``step`` runs under
    ``torch.profiler`` with ``profile_memory=True``: every allocation and free is an event with
    its size, and the running sum over them in time order peaks at the answer. Warm ``step``
    first (caches, lazy initialisation).
    """
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        step()
    stack = list(prof.profiler.kineto_results.experimental_event_tree())  # type: ignore[union-attr]
    allocs = []
    while stack:
        e = stack.pop()
        if e.tag.name == "Allocation":
            allocs.append((e.start_time_ns, int(e.extra_fields.alloc_size)))
        stack.extend(e.children)
    cur = peak = 0
    for _, size in sorted(allocs):
        cur += size
        peak = max(peak, cur)
    return peak


def window_curve(
    returns: list[float], ends: list[int], steps: int, window: int = WINDOW
) -> np.ndarray:
    """Mean return of the episodes ending in each ``window``-step window, over env steps.

    A window in which no episode ends carries the previous window's value (0 before the
    first episode ends), so every window weighs the same whatever the episodes' lengths.
    """
    n = max(1, steps // window)
    out = np.zeros(n)
    r, e = np.asarray(returns, dtype=float), np.asarray(ends)
    prev = 0.0
    for i in range(n):
        sel = (e > i * window) & (e <= (i + 1) * window)
        prev = float(r[sel].mean()) if sel.any() else prev
        out[i] = prev
    return out


def family(game: str) -> str:
    """The benchmark family a game belongs to: ``MinAtar`` or ``classic control``.

    Effects are averaged within a family only: a CartPole return and a MinAtar return are not
    on one scale, and one family's result must not hide the other's.
    """
    return game.split("/")[0] if "/" in game else "classic control"
