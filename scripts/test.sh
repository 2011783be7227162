#!/usr/bin/env bash
# Set up everything the tests need, then run every check: lint, format, types, import layers,
# the page's unit tests and the whole test suite.
#
# The first run on a fresh machine, as root on Debian, installs the system packages the tests use
# (scripts/system-packages.sh: Chromium, npm, Docker's engine, docker-compose, debootstrap and
# PostgreSQL, about a minute), then .venv with the Python packages (a few minutes), then uPlot
# from the npm registry. Elsewhere it says which system packages are missing and how to get
# them; the tests that need one then fail naming it.
#
# The suite runs in PIEZO_TEST_WORKERS processes (default 1; more take a test file at a time,
# longest first), then the compose demo's test alone. Arguments go to pytest instead
# (bash scripts/test.sh tests/sim).
set -euo pipefail
cd "$(dirname "$0")/.."
started=$SECONDS
bash scripts/system-packages.sh
bash scripts/setup.sh
echo "== set up in $((SECONDS - started)) s"
echo "== ruff check";        .venv/bin/ruff check .
echo "== ruff format";       .venv/bin/ruff format --check .
echo "== mypy";              .venv/bin/mypy
echo "== import contracts";  .venv/bin/lint-imports
echo "== page units";        node --test frontend/tests/
# One process by default: on a 2-core machine two workers took the suite from 24 to 16 minutes,
# but beside each other the tests of a board on its own clock were starved into faults (the
# late-host test, commissioning over TCP). A machine with more cores can set PIEZO_TEST_WORKERS.
workers=${PIEZO_TEST_WORKERS:-1}
parallel=()
[ "$workers" -gt 1 ] && parallel=(-n "$workers" --dist loadfile)
set +e
if [ $# -gt 0 ]; then
    echo "== pytest $* ($workers worker(s))"
    .venv/bin/python -m pytest "${parallel[@]}" "$@"
    status=$?
else
    # The compose demo's test alone, after the rest: its containers' loops run at normal
    # priority (the container is refused SCHED_FIFO), and beside the parallel suite's own
    # consoles at real-time priority the machine paused them for over 200 ms.
    echo "== pytest, all but the compose demo ($workers worker(s))"
    .venv/bin/python -m pytest "${parallel[@]}" -m "not docker"
    status=$?
    echo "== pytest, the compose demo alone"
    .venv/bin/python -m pytest -m docker -p no:cacheprovider
    docker_status=$?
    [ "$status" -eq 0 ] && status=$docker_status
fi
set -e
echo "== suite and set-up took $((SECONDS - started)) s"
if [ "$status" -eq 5 ]; then
    echo "pytest collected no tests: failing, a run without tests proves nothing" >&2
    exit 1
fi
exit "$status"
