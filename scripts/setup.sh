#!/usr/bin/env bash
# Make .venv with the pinned requirements.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# No wheel cache: wheels downloaded from an index would otherwise stay in ~/.cache/pip beside
# the 1.9 GB venv (torch, ray, pyarrow), on disks that CI has found full.
.venv/bin/python -m pip install -q --no-cache-dir --disable-pip-version-check -r requirements.txt
touch .venv/.installed
