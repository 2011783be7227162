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
    # The compose demo's images build beside the parallel tests (downloads and disk, mostly),
    # so that its test at the end takes its build from the cache; the solo tests wait for it.
    prebuild=
    mkdir -p artifacts
    if [ "${PIEZO_SKIP_DOCKER:-}" != "1" ] && command -v docker-compose >/dev/null 2>&1; then
        bash docker/prebuild.sh >artifacts/docker-prebuild.log 2>&1 &
        prebuild=$!
    fi
    echo "== pytest, all but the solo and compose tests ($workers worker(s))"
    phase=$SECONDS
    .venv/bin/python -m pytest "${parallel[@]}" -m "not docker and not solo"
    status=$?
    echo "== took $((SECONDS - phase)) s"; phase=$SECONDS
    if [ -n "$prebuild" ]; then
        wait "$prebuild" || true
        echo "== the compose demo's images, built beside them: $(tail -n 1 artifacts/docker-prebuild.log)"
        phase=$SECONDS
    fi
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
    # The private engine the images were built on, if the build started it, goes too.
    if [ -n "$prebuild" ] && grep -q "^prebuild: engine started" artifacts/docker-prebuild.log; then
        bash docker/engine.sh stop
    fi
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
