#!/usr/bin/env bash
# Set up, then run the main job on the simulated stage. Until the console server lands this is
# the simulator benchmark: a 5 s drive pattern, speed and accuracy against scipy references.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/piezo-console bench sim "$@"
