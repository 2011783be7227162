#!/usr/bin/env bash
# Create .venv (if missing) and install the project with its development tools.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[dev]'
# The browser console's plotting library, from the npm registry (exact version, package-lock).
if command -v npm >/dev/null 2>&1; then
    (cd frontend && npm ci --no-audit --no-fund --silent)
else
    echo "setup: npm not found: the browser console at / will report itself not installed" >&2
fi
# The simulator's integrator, compiled once into sim/__pycache__ (numba's cache, 4 s): every
# console and test process after this loads it in a fraction of a second, instead of the first
# ones compiling it side by side.
.venv/bin/python -m backend.cli scenario paper >/dev/null
