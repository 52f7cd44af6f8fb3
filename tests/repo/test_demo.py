"""`python -m hlgauss_torch.demo` (the README's main job) runs end to end on a tiny budget."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("matplotlib")


def test_demo_runs_and_writes_table_and_plot(tmp_path: Path) -> None:
    plot = tmp_path / "demo.png"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "hlgauss_torch.demo",
            "--steps",
            "600",
            "--no-progress",
            "--plot",
            str(plot),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env={**os.environ, "HLGAUSS_QUICK": "1", "MPLBACKEND": "Agg"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "| HL-Gauss (cross-entropy) |" in proc.stdout
    assert "| MSE (regression) |" in proc.stdout
    assert plot.exists() and plot.stat().st_size > 1000
