"""scripts/gpu_check.sh's dry run (CPU, toy sizes) runs every step of the GPU check and writes the
report the docs' GPU table is made from, so the script cannot rot before a GPU runs it. A run,
not a timing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import PROJECT_ROOT


def test_gpu_check_dry_run_writes_its_report(small_synthetic_shards: Path, tmp_path: Path) -> None:
    out = tmp_path / "gpu_check.json"
    command = ["bash", "scripts/gpu_check.sh", "--dry-run", "--out", str(out),
               "--shards", str(small_synthetic_shards)]  # fmt: skip
    environment = {**os.environ, "PY": sys.executable}
    result = subprocess.run(command, cwd=PROJECT_ROOT, capture_output=True, text=True,
                            timeout=600, env=environment)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["dry_run"] and report["device"] == "cpu" and report["passed"]
    assert report["tests"]["returncode"] == 0 and "passed" in report["tests"]["summary"]
    training = report["training"]
    assert training["steps"] == 3 and training["loss_first_median"] > 0
    assert report["bench_train"]["tiny"]["samples_per_second"] > 0
    assert report["prediction"]["frames"] >= 1 and report["prediction"]["frames_per_second"] > 0
    # The table the docs show is the report's, as --table prints it.
    command = [sys.executable, "scripts/gpu_check.py", "--table", "--out", str(out)]
    table = subprocess.run(command, cwd=PROJECT_ROOT, capture_output=True, text=True, check=True)
    rows = table.stdout.splitlines()
    assert rows[0].startswith("| GPU |") and "(dry run)" in rows[2]
    assert rows[0] in (PROJECT_ROOT / "docs" / "benchmarks.md").read_text()
