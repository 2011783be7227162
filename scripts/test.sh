#!/usr/bin/env bash
# Set up, then run every check: lint, format, types, import layers, and the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
echo "== ruff check";        .venv/bin/ruff check .
echo "== ruff format";       .venv/bin/ruff format --check .
echo "== mypy";              .venv/bin/mypy
echo "== import contracts";  .venv/bin/lint-imports
echo "== page units";        node --test frontend/tests/
echo "== pytest"
set +e
.venv/bin/python -m pytest "$@"
status=$?
set -e
if [ "$status" -eq 5 ]; then
    echo "pytest collected no tests: failing, a run without tests proves nothing" >&2
    exit 1
fi
exit "$status"
