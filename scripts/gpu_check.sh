#!/usr/bin/env bash
# The GPU check, for the day a CUDA machine is available (docs/benchmarks.md, "The GPU check"):
# the test suite with CUDA present, 300 full-preset steps in bf16 (the loss must fall),
# `make bench-train`'s rows, prediction speed and peak memory, into one JSON (default
# gpu_check.json) that the docs' GPU table is made from (scripts/gpu_check.py --table).
#
#   bash scripts/gpu_check.sh [--out gpu_check.json] [--device cuda:N] [--shards DIR]
#   bash scripts/gpu_check.sh --dry-run [--shards DIR]   # CPU, toy sizes: what CI runs
#
# Exit status 0 when the tests pass and the loss fell (a dry run: when it ran).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY=${PY:-.venv/bin/python}
exec "$PY" scripts/gpu_check.py "$@"
