"""pipeline.memory: glibc keeps the freed blocks of a frame's large arrays for the next frame."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import PROJECT_ROOT

#: A child process allocates three 7.7 MB arrays (a KITTI scan's projection and two of its kind)
#: and frees them, 50 times, and prints its minor page faults over the loop. Freed together they
#: leave more free memory at the top of the heap than glibc's default trim threshold (twice the
#: largest block freed), which it then returns to the kernel.
_FAULTS_OF_REPEATED_ARRAYS = """
import resource, sys
import numpy as np
from pipeline.memory import keep_freed_memory
if sys.argv[1] == "kept":
    assert keep_freed_memory()
np.ones(1_000_000).sum()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    arrays = [np.ones((8, 120_000)) for _ in range(3)]
    del arrays
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    command = [sys.executable, "-c", _FAULTS_OF_REPEATED_ARRAYS, mode]
    result = subprocess.run(command, cwd=PROJECT_ROOT, capture_output=True, text=True, check=True)
    return int(result.stdout)


def test_freed_arrays_are_reused_without_page_faults() -> None:
    """By default each round's arrays are fresh pages, faulted in one by one (1,900 pages a 7.7 MB
    array); with the thresholds fixed the same pages come back."""
    default, kept = _faults("default"), _faults("kept")
    assert default > 50 * 1_000, default
    assert kept < 6_000, kept  # at most the first round's three arrays
