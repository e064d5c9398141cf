#!/usr/bin/env bash
# Make .venv with the pinned requirements.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# No wheel cache: the venv alone is 1.9 GB (torch, ray, pyarrow), and a cache would double it.
.venv/bin/python -m pip install -q --no-cache-dir --disable-pip-version-check -r requirements.txt
touch .venv/.installed
