#!/usr/bin/env bash
# The system packages the tests use, in one place. Each part is checked by what the tests call;
# as root on Debian the missing ones are installed with apt-get, elsewhere this says which are
# missing and how to get them (the tests that need a missing part then fail naming it).
#
#   part                     Debian package   used by
#   /usr/bin/chromium        chromium         the page's tests in a real browser (tests/browser,
#                                             tests/package), `bench console`, the screenshots
#   node, npm                npm              the page's unit tests (node --test) and uPlot from
#                                             the npm registry (scripts/setup.sh)
#   dockerd                  docker.io        the compose demo's smoke test (tests/docker)
#   docker-compose           docker-compose   reads docker/compose.yaml in that test
#   debootstrap              debootstrap      the stand-in python:3.12-slim base image there
#   initdb, postgres         postgresql       the store's tests on a real PostgreSQL server
#
# Usage: bash scripts/system-packages.sh [--check]   (--check: report only, install nothing)
set -euo pipefail

missing=()
[ -x /usr/bin/chromium ] || missing+=(chromium)
{ command -v node && command -v npm; } >/dev/null 2>&1 || missing+=(npm)
command -v dockerd >/dev/null 2>&1 || missing+=(docker.io)
command -v docker-compose >/dev/null 2>&1 || missing+=(docker-compose)
command -v debootstrap >/dev/null 2>&1 || missing+=(debootstrap)
compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null || missing+=(postgresql)

if [ "${#missing[@]}" -eq 0 ]; then
    echo "system packages: all present (chromium, npm, docker.io, docker-compose, debootstrap, postgresql)"
    exit 0
fi

if [ "${1:-}" != "--check" ] && [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "system packages: installing ${missing[*]} with apt-get (the first run: a few minutes)"
    export DEBIAN_FRONTEND=noninteractive
    started=$SECONDS
    apt-get update -qq
    apt-get install -y -qq "${missing[@]}" >/dev/null
    echo "system packages: installed in $((SECONDS - started)) s"
    exit 0
fi

echo "system packages: missing ${missing[*]}" >&2
echo "  on Debian or Ubuntu, as root: apt-get install -y ${missing[*]}" >&2
echo "  (the tests that need them will fail, each naming the part it lacks)" >&2
exit 0
