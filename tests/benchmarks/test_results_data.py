"""Evidence stored as data: one runs file a sweep, summaries of aggregates, numbers written once."""

from __future__ import annotations

import hashlib
import json
import lzma
import math
import re
import shlex
import subprocess
from pathlib import Path
from typing import Any

import pytest
from _helpers import ROOT

from benchmarks import _common, report


@pytest.fixture(autouse=True)
def _full_size(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests read and write full-size results: CI's ``HLGAUSS_QUICK=1`` would send the
    stores and summaries to their ``*_quick`` twins."""
    monkeypatch.delenv("HLGAUSS_QUICK", raising=False)


@pytest.fixture
def results(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty results folder in place of ``benchmarks/results``."""
    monkeypatch.setattr(_common, "RESULTS", tmp_path)
    return tmp_path


def _shutil_rmtree(path: Path) -> None:
    for p in sorted(path.rglob("*"), reverse=True):
        p.rmdir() if p.is_dir() else p.unlink()
    path.rmdir()


# --- the store ---------------------------------------------------------------------------


def test_runs_file_keeps_every_run_and_a_fresh_clone_reads_it(results: Path) -> None:
    store = _common.RawStore("toy", quick=False)
    store.save("b__1", {"area": 2.0, "curve": [1.0, float("nan")]})
    store.save("a__0", {"area": 1.0, "curve": [0.5]})
    info = store.write_runs({"torch": "x"})
    path = results / "toy" / "runs.jsonl.xz"
    assert info == {
        "file": "toy/runs.jsonl.xz",
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "rows": 2,
    }
    rows = [json.loads(line) for line in lzma.open(path, "rt")]
    assert [r["key"] for r in rows] == ["a__0", "b__1"]
    assert rows[0] == {
        "key": "a__0",
        "versions": {"torch": "x"},
        "record": {"area": 1.0, "curve": [0.5]},
    }
    # a fresh clone: no per-run cache, the runs file alone
    _shutil_rmtree(results / "toy" / "raw")
    fresh = _common.RawStore("toy", quick=False)
    assert fresh.has("b__1") and not fresh.has("c__0")
    (a, b) = fresh.load_all()
    assert a == {"area": 1.0, "curve": [0.5]} and math.isnan(b["curve"][1])
    # the same runs write the same bytes (no timestamp in the file)
    assert fresh.write_runs()["sha256"] == info["sha256"]


def test_runs_copied_into_the_cache_join_the_runs_file(results: Path) -> None:
    store = _common.RawStore("toy", quick=False)
    store.save("a__0", {"area": 1.0})
    store.write_runs({"torch": "old"})
    _shutil_rmtree(results / "toy" / "raw")
    # runs made elsewhere (another clone) copied into raw/, one of them a re-run of a__0
    store = _common.RawStore("toy", quick=False)
    store.save("a__1", {"area": 3.0})
    store.save("a__0", {"area": 1.5})
    store.write_runs({"torch": "new"})
    rows = _common.read_runs(results / "toy" / "runs.jsonl.xz")
    assert [(r["key"], r["record"]["area"], r["versions"]) for r in rows] == [
        ("a__0", 1.5, {"torch": "new"}),
        ("a__1", 3.0, {"torch": "new"}),
    ]
    # an unchanged run keeps the versions it was first written with
    store.save("a__2", {"area": 4.0})
    store.write_runs({"torch": "newer"})
    versions = {r["key"]: r["versions"]["torch"] for r in _common.read_runs(store.runs_path)}
    assert versions == {"a__0": "new", "a__1": "new", "a__2": "newer"}


def test_a_partial_summary_is_written_beside_the_complete_one(results: Path, capsys) -> None:
    store = _common.RawStore("toy", quick=False)
    store.save("a__0", {"area": 1.0})
    full = _common.write_outputs("toy", False, {"runs": [{}]}, "# full\n", store)
    assert json.loads(full.with_suffix(".json").read_text())["runs"]["summarised"] == 1
    part = _common.write_outputs(
        "toy", False, {"runs": []}, "# part\n", store, complete=False, command="python -m x"
    )
    assert part.name == "toy_partial"
    assert (results / "toy.md").read_text() == "# full\n"
    assert "`python -m x`" in capsys.readouterr().out


def _toy_run(variant: str, seed: int, area: float) -> dict[str, Any]:
    from benchmarks.rl_diagnose import config

    spec = TOY_VARIANTS[variant]
    _, cfg, steps = config(variant, False, "CartPole-v1", spec)
    return {
        "game": "CartPole-v1",
        "variant": variant,
        "loss": spec[0],
        "factor": spec[1],
        "seed": seed,
        "steps": steps,
        "area": area,
        "final_window": area,
        "window_curve": [area / 2, area],
        "diagnostics": [],
        "hyperparameters": {k: str(v) for k, v in cfg.items()} | {"overrides": str(spec[2])},
    }


TOY_VARIANTS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "mse": ("mse", "default", {}),
    "hl_gauss": ("hl_gauss", "default", {}),
}


def _toy_sweep(argv: list[str]) -> None:
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("matplotlib")
    from benchmarks.rl_diagnose import sweep

    baseline = {"mse": "mse", "hl_gauss": "hl_gauss"}
    sweep("toy", TOY_VARIANTS, baseline, ("CartPole-v1",), "toy", argv, seeds=3)


def test_a_subset_never_overwrites_the_complete_sweep_summary(results: Path, capsys) -> None:
    store = _common.RawStore("toy", quick=False)
    for seed in range(3):
        store.save(f"CartPole-v1__mse__{seed}", _toy_run("mse", seed, 10.0 + seed))
        store.save(f"CartPole-v1__hl_gauss__{seed}", _toy_run("hl_gauss", seed, 20.0 + seed))
    _toy_sweep(["--no-train"])
    complete = (results / "toy.json").read_text()
    payload = json.loads(complete)
    assert payload["plan"] == {"planned": 6, "done": 6}
    assert payload["runs"]["rows"] == payload["runs"]["summarised"] == 6
    assert payload["command"] == "python -m benchmarks.toy --no-train"
    # a resume command for a subset: the complete summary stays as it was
    _toy_sweep(["--no-train", "--seeds", "2", "--variants", "hl_gauss"])
    assert (results / "toy.json").read_text() == complete
    partial = json.loads((results / "toy_partial.json").read_text())
    assert partial["runs"]["summarised"] == 2
    assert "python -m benchmarks.toy --no-train" in capsys.readouterr().out
    # from a fresh clone (the runs file alone) the full command rebuilds the same numbers
    _shutil_rmtree(results / "toy" / "raw")
    (results / "toy.json").unlink()
    _toy_sweep(["--no-train"])
    rebuilt = json.loads((results / "toy.json").read_text())
    assert json.dumps(rebuilt["summary"]) == json.dumps(payload["summary"])
    assert rebuilt["runs"] == payload["runs"]


# --- the committed results ---------------------------------------------------------------


def test_no_results_file_is_over_3_mb() -> None:
    tracked = subprocess.run(
        ["git", "ls-files", "benchmarks/results"], cwd=ROOT, capture_output=True, text=True
    ).stdout.split()
    if not tracked:
        pytest.skip("not a git checkout")
    big = [
        p for p in tracked if (ROOT / p).exists() and (ROOT / p).stat().st_size > report.MAX_BYTES
    ]
    assert not big
    assert not [p for p in tracked if "/raw/" in p], "per-run files are a local cache"


def test_pages_index_and_runs_files_are_current() -> None:
    """Each generated part of the pages, results/INDEX.md and each summary's runs file."""
    pytest.importorskip("matplotlib")
    assert report.problems() == [], "run `python -m benchmarks.report`"


def test_each_sweep_summary_names_a_runs_file_holding_its_runs() -> None:
    names = [n for n in report.results_files() if "file" in (report.summary(n).get("runs") or {})]
    assert {"rl_long", "rl_diagnose", "rl_compare", "rl_noise", "rl_scale"} <= set(names)
    for name in names:
        runs = report.summary(name)["runs"]
        rows = _common.read_runs(report.RESULTS / runs["file"])
        assert len(rows) == runs["rows"] >= runs["summarised"] > 0, name
        assert all(r["versions"].get("torch") for r in rows), name


def test_generated_parts_fail_when_stale(tmp_path: Path) -> None:
    spec = "rl_scale:summary,effects,MinAtar,hl_gauss_w1_vs_mse_w1,area:pct_ci"
    est, lo, hi = report.lookup("rl_scale", spec.split(":")[1].split(","))
    right = f"{report.pct(est)} [{report.pct(lo)}, {report.pct(hi)}]"
    text = f"level <!-- generated:{spec} -->+99 % [+1 %, +2 %]<!-- /generated --> here"
    assert report.fill(text) == text.replace("+99 % [+1 %, +2 %]", right)
    assert report.fill(report.fill(text)) == report.fill(text)
    with pytest.raises(KeyError, match="no summary,effects,MinAtar,nothing"):
        report.value("rl_scale:summary,effects,MinAtar,nothing:pct")


def test_readme_test_commands_are_the_ones_ci_runs() -> None:
    readme = (ROOT / "README.md").read_text()
    (block,) = [b for b in re.findall(r"```bash\n(.*?)```", readme, re.S) if "pytest" in b]
    readme_pytest = [shlex.split(line.strip()) for line in block.splitlines() if "pytest" in line]
    ci = (ROOT / ".ci" / "run").read_text()
    ci_pytest = [
        shlex.split(line) for line in ci.splitlines() if line.startswith("python -m pytest")
    ]
    assert readme_pytest == ci_pytest
    assert "export HLGAUSS_QUICK=1" in block and "export HLGAUSS_QUICK=1" in ci


# --- the conversion lost nothing ---------------------------------------------------------


def _before_conversion() -> str:
    """The last revision whose summaries embedded the runs (the parent of the conversion)."""
    out = subprocess.run(
        ["git", "log", "-1", "--format=%H", "--diff-filter=D", "--", "benchmarks/results/*/raw/*"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    if out.returncode != 0 or not out.stdout.strip():
        pytest.skip("no git history with the per-run files")
    return out.stdout.strip() + "^"


@pytest.mark.slow
def test_the_runs_files_hold_every_run_the_old_files_did() -> None:
    from benchmarks import convert_results

    rev = _before_conversion()
    for name in convert_results.SWEEPS:
        convert_results.verify(name, rev, numbers=False)
    # and a summary rebuilt from a runs file alone has the numbers of the summary it replaced
    convert_results.verify("nonstationarity", rev, numbers=True)


def test_a_run_missing_from_the_runs_file_fails_the_check(monkeypatch) -> None:
    from benchmarks import convert_results

    rows = _common.read_runs(report.RESULTS / "nonstationarity" / _common.RUNS_FILE)
    records = {row["key"]: row["record"] for row in rows}
    lost = dict(records, **{"l2_9": dict(records["l2_0"], seed=9)})
    old = {"runs": list(records.values())}
    monkeypatch.setattr(convert_results, "old_files", lambda rev, name: (old, lost))
    with pytest.raises(SystemExit, match="1 runs of x are not in the runs file"):
        convert_results.verify("nonstationarity", "x", numbers=False)
    # a run only the old summary held
    old_extra = {"runs": [*records.values(), dict(records["l2_0"], seed=9)]}
    monkeypatch.setattr(convert_results, "old_files", lambda rev, name: (old_extra, records))
    with pytest.raises(SystemExit, match="in no per-run file"):
        convert_results.verify("nonstationarity", "x", numbers=False)


def test_a_table_block_copies_its_results_table() -> None:
    table = report.results_table("ablations", "Representation")
    assert table.splitlines()[:2] == ["| method | RMSE |", "|---|---|"]
    assert table in (report.RESULTS / "ablations.md").read_text()
    stale = "<!-- generated:table:ablations:Representation -->\n| old |\n<!-- /generated -->"
    assert report.fill(stale) == stale.replace("| old |", table)
    with pytest.raises(KeyError, match="has no section 'Nothing'"):
        report.results_table("ablations", "Nothing")


def test_a_stale_figure_is_found(tmp_path: Path, monkeypatch) -> None:
    pytest.importorskip("matplotlib")
    figure = tmp_path / "figure.png"
    report.measured_figure(figure)
    assert report.png_text(figure)["Description"] == report.figure_data()
    monkeypatch.setattr(report, "FIGURE", figure)
    assert not [p for p in report.problems() if "figure" in p]
    # the same figure after a result it shows changed
    monkeypatch.setattr(report, "figure_data", lambda: "another hash")
    assert [p for p in report.problems() if "figure.png is stale" in p]
