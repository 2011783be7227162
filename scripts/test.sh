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
# The suite runs in PIEZO_TEST_WORKERS processes (default: one per core; each takes the next
# test from its share, longest files first, and from the other's when done), then the tests
# marked solo one at a time (a board on its own clock), then the compose demo's test alone.
# Arguments go to pytest instead, in the same workers (bash scripts/test.sh tests/sim).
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
tests_started=$SECONDS
workers=${PIEZO_TEST_WORKERS:-$(nproc)}
parallel=()
[ "$workers" -gt 1 ] && parallel=(-n "$workers" --dist worksteal)
set +e
if [ $# -gt 0 ]; then
    echo "== pytest $* ($workers worker(s))"
    .venv/bin/python -m pytest "${parallel[@]}" "$@"
    status=$?
else
    echo "== pytest, all but the solo and compose tests ($workers worker(s))"
    phase=$SECONDS
    .venv/bin/python -m pytest "${parallel[@]}" -m "not docker and not solo"
    status=$?
    echo "== took $((SECONDS - phase)) s"; phase=$SECONDS
    # Tests that judge the host by its lateness (a board on its own clock): beside the
    # parallel suite's consoles and browsers (more than two CPU hogs' worth) the lateness
    # would be the other workers'.
    echo "== pytest, the solo tests, one at a time"
    .venv/bin/python -m pytest -m solo -p no:cacheprovider
    solo_status=$?
    echo "== took $((SECONDS - phase)) s"; phase=$SECONDS
    # The compose demo's test alone, after the rest: its containers' loops run at normal
    # priority (the container is refused SCHED_FIFO), and beside the parallel suite's own
    # consoles at real-time priority the machine paused them for over 200 ms.
    echo "== pytest, the compose demo alone"
    .venv/bin/python -m pytest -m docker -p no:cacheprovider
    docker_status=$?
    echo "== took $((SECONDS - phase)) s"
    for s in $solo_status $docker_status; do
        [ "$status" -eq 0 ] && status=$s
    done
fi
set -e
echo "== the tests took $((SECONDS - tests_started)) s; with set-up and checks $((SECONDS - started)) s"
if [ "$status" -eq 5 ]; then
    echo "pytest collected no tests: failing, a run without tests proves nothing" >&2
    exit 1
fi
exit "$status"
