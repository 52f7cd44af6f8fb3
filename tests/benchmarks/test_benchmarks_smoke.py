"""Smoke test of ``benchmarks/loss_speed.py``: the quick mode runs and writes complete results.

Timings are never asserted: only that the benchmark runs, that its accuracy gate (float64
reference, run before any timing) passed, and that the JSON has the keys the reports rely on.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _helpers import ROOT

SCRIPT = ROOT / "benchmarks" / "loss_speed.py"

pytestmark = pytest.mark.skipif(not SCRIPT.exists(), reason="benchmarks/ not present")


def _run(args: list[str], out: Path, env_quick: bool = False) -> dict:
    env = dict(os.environ)
    if env_quick:
        env["HLGAUSS_QUICK"] = "1"
    proc = subprocess.run(
        [sys.executable, *args, "--out", str(out), "--device", "cpu"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads((out / "loss_speed.json").read_text())


@pytest.mark.slow
def test_loss_speed_quick_mode(tmp_path: Path) -> None:
    res = _run([str(SCRIPT), "--quick"], tmp_path)

    assert res["finished"] is True
    assert res["meta"]["quick"] is True
    for key in ("machine", "rounds", "threads", "loadavg_start", "shapes", "started"):
        assert key in res["meta"]
    for key in ("torch", "hlgauss_torch", "python", "cpu_count", "device"):
        assert key in res["meta"]["machine"]

    assert res["accuracy"]["passed"] is True, res["accuracy"]["failed"]
    assert res["accuracy"]["checks"]

    families = {r["family"] for r in res["timings"]}
    assert families == {"hl_gauss", "two_hot", "c51_projection"}
    hl = [r for r in res["timings"] if r["family"] == "hl_gauss"]
    for r in hl:
        for name in ("paper", "ours", "floor"):
            c = r["candidates"][name]
            assert c["median_wall_us"] > 0 and c["median_cpu_us"] >= 0
            assert "paper" in c["ratio"] and "floor" in c["ratio"]
            assert c["ratio"]["paper"]["wall"] > 0
        assert r["candidates"]["paper"]["ratio"]["paper"]["wall"] == pytest.approx(1.0)
        assert len(r["loadavg"]) == 3

    mem = {(m["family"], m["candidate"]) for m in res["memory"] if m["multiple"] is not None}
    assert ("hl_gauss", "ours") in mem and ("hl_gauss", "paper") in mem
    floor = [
        m["multiple"]
        for m in res["memory"]
        if m["family"] == "hl_gauss" and m["candidate"] == "floor"
    ]
    # one log_softmax forward + backward holds the log-probs and the gradient: 2x the logits
    assert floor and all(1.9 < f < 2.2 for f in floor)

    assert "ours" in res["goals"]
    md = (tmp_path / "loss_speed.md").read_text()
    assert "HL-Gauss" in md and "Accuracy gate" in md


@pytest.mark.slow
def test_loss_speed_module_entry_point_env_quick(tmp_path: Path) -> None:
    res = _run(
        [
            "-m",
            "benchmarks.loss_speed",
            "--families",
            "hl_gauss",
            "--shapes",
            "(32, 51)",
            "--rounds",
            "2",
        ],
        tmp_path,
        env_quick=True,
    )
    assert res["meta"]["quick"] is True
    assert res["accuracy"]["passed"] is True
    assert [r["shape"] for r in res["timings"]] == ["(32, 51)"]


def test_compare_trees_probe_imports_the_given_tree(tmp_path: Path) -> None:
    from benchmarks import compare_trees

    # a tree whose hlgauss_torch is a stub: the probe must import it, not the installed one
    stub = tmp_path / "hlgauss_torch"
    stub.mkdir()
    (stub / "__init__.py").write_text("raise ImportError('the stub tree was imported')\n")
    with pytest.raises(RuntimeError, match="the stub tree was imported"):
        compare_trees._run_probe(tmp_path, "loss", quick=True)
    figures = compare_trees._run_probe(ROOT, "loss", quick=True)
    assert len(figures) == 6 and all(v > 0 for v in figures.values())
