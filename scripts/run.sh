#!/usr/bin/env bash
# Set up, then start the console on the simulated stage. It prints its address; Ctrl-C stops it
# (drives to zero, recorder closed). Arguments go to `piezo-console serve` (e.g. --port 8080).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/piezo-console serve "$@"
