"""The label benchmark runs against the stages as they are: it reads their in-memory upstream
keys (a renamed key once broke it unnoticed until `make bench`). A run, not a timing."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import PROJECT_ROOT


def test_bench_labels_runs_every_case() -> None:
    command = [sys.executable, "scripts/bench_labels.py", "--repeats", "1"]
    result = subprocess.run(command, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    for frame_id in ("000000", "000001", "000002"):
        assert any(line.startswith(f"{frame_id}+10 cars") for line in lines), result.stdout
    assert result.stdout.count("search tables of this calibration") == 3
