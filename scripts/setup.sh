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
