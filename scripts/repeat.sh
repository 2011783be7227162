#!/usr/bin/env bash
# Run a selection of tests N times and say which runs failed and how:
#   bash scripts/repeat.sh 30 tests/api/test_loop_safety.py tests/ioc/test_ioc.py
#   HOGS=2 bash scripts/repeat.sh 30 -k stop        # with two CPU hogs running meanwhile
# Each run's whole output is kept in artifacts/repeat/run-K.log; at the end, one line per
# failed test with the runs it failed in, and "P of N runs passed" (exit 1 if any failed).
set -uo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 1 ] || ! [[ $1 =~ ^[1-9][0-9]*$ ]]; then
    echo "usage: bash scripts/repeat.sh N [pytest arguments]" >&2
    exit 2
fi
runs=$1
shift
[ -x .venv/bin/python ] || bash scripts/setup.sh
logs=artifacts/repeat
rm -rf "$logs"
mkdir -p "$logs"
hogs=()
for _ in $(seq 1 "${HOGS:-0}"); do
    python3 -c 'while True: pass' &
    hogs+=($!)
done
trap '[ ${#hogs[@]} -eq 0 ] || kill "${hogs[@]}" 2>/dev/null' EXIT
passed=0
for k in $(seq 1 "$runs"); do
    started=$SECONDS
    .venv/bin/python -m pytest -p no:cacheprovider -q -rfE "$@" >"$logs/run-$k.log" 2>&1
    status=$?
    summary=$(grep -E '^(=+ )?[0-9]+ (passed|failed|error)' "$logs/run-$k.log" | tail -n 1)
    if [ "$status" -eq 0 ]; then
        passed=$((passed + 1))
        echo "run $k/$runs: passed ($((SECONDS - started)) s) ${summary//=/}"
    else
        echo "run $k/$runs: FAILED ($((SECONDS - started)) s, exit $status) ${summary//=/}"
        grep -E '^(FAILED|ERROR) ' "$logs/run-$k.log" | sed "s/^/    /"
        grep -E '^(FAILED|ERROR) ' "$logs/run-$k.log" | cut -d' ' -f2 | sed "s/\$/ $k/" \
            >>"$logs/failures"
    fi
done
echo
if [ -s "$logs/failures" ]; then
    echo "failed tests (the runs they failed in; each run's output in $logs/):"
    awk '{runs[$1] = runs[$1] " " $2} END {for (t in runs) print "  " t ":" runs[t]}' \
        "$logs/failures" | sort
fi
echo "$passed of $runs runs passed"
[ "$passed" -eq "$runs" ]
