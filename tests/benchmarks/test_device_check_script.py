"""The device check's smoke mode on the CPU: every check runs (the CUDA-only one says it is
skipped), and the results go to the untracked *_quick files only."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from benchmarks import device_check
from hlgauss_torch import native


@pytest.mark.slow
def test_quick_mode_on_cpu_passes_and_writes_only_the_quick_results(tmp_path: Path) -> None:
    res = device_check.main(["--quick", "--device", "cpu", "--out", str(tmp_path)])
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "device_check_quick.json",
        "device_check_quick.md",
    ]
    saved = json.loads((tmp_path / "device_check_quick.json").read_text())
    assert saved["meta"]["quick"] is True and saved["meta"]["device"] == "cpu"
    checks = res["checks"]
    assert set(checks) == set(device_check.CHECKS)
    statuses = {name: device_check._status(r) for name, r in checks.items()}
    assert statuses == {**dict.fromkeys(checks, "pass"), "no_sync": "skipped"}, {
        n: r for n, r in checks.items() if statuses[n] == "fail"
    }
    assert "CUDA only" in checks["no_sync"]["skipped"]
    backends = {c["backend"] for c in checks["accuracy"]["cases"]}
    assert backends == ({"native", "pytorch"} if native.available() else {"pytorch"})
    hl = checks["timing"]["shapes"]["(32, 51)"]["hl_gauss"]["ours"]["ratio"]
    assert "paper" in hl
    md = (tmp_path / "device_check_quick.md").read_text()
    assert "| no_sync | skipped | CUDA only" in md


def test_accuracy_check_catches_a_wrong_loss(monkeypatch: pytest.MonkeyPatch) -> None:
    # the reference is independent of the library: a loss that is off by 1e-3 must fail
    real = device_check._module

    def skewed(kind: str, k: int, reduction: str) -> object:
        module = real(kind, k, reduction)
        forward = module.forward
        module.forward = lambda *args, **kwargs: forward(*args, **kwargs) * 1.001
        return module

    monkeypatch.setattr(device_check, "_module", skewed)
    row = device_check._run_case(device_check.CASES[0], device_check.torch.device("cpu"), 0)
    assert row["passed"] is False
