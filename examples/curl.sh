#!/usr/bin/env bash
# The same from curl: health, a move and its metrics, a relative move, the state, and the
# move's recorded telemetry downloaded as CSV. Needs only bash, curl and sed.
#
#   bash examples/curl.sh [URL] [TARGET_UM]       (default http://127.0.0.1:8000, 300)
#
# With a token on the console, export PIEZO_CONSOLE_TOKEN first. Writes move.csv here. It takes
# the control lease first (POST /lease) and sends its token with every command.
set -euo pipefail
url=${1:-http://127.0.0.1:8000}/api/v1
target=${2:-300}
auth=()
[ -n "${PIEZO_CONSOLE_TOKEN:-}" ] && auth=(-H "Authorization: Bearer $PIEZO_CONSOLE_TOKEN")
lease=()
post() {  # POST JSON; print the body; fail with the server's message on an HTTP error
    curl -sS --fail-with-body "${auth[@]}" "${lease[@]}" -H "X-Client-Id: curl" \
        -H "Content-Type: application/json" -X POST "$url$1" -d "$2"
}
get() { curl -sS --fail-with-body "${auth[@]}" "$url$1"; }
field() { sed -nE "s/.*\"$1\": ?\"?([^,\"}]*)\"?.*/\1/p"; }

curl -sS --fail "$url/health"; echo
token=$(post /lease '{}' | field lease_token)
lease=(-H "X-Lease-Token: $token")
wait_move() {  # poll GET /moves/{id} until the move is finished and its metrics are in
    local record status
    for _ in $(seq 1 500); do
        record=$(get "/moves/$1")
        status=$(echo "$record" | field status)
        if [ "$status" != queued ] && [ "$status" != moving ] &&
            { [ "$status" != settled ] || ! echo "$record" | grep -q '"metrics":null'; }; then
            echo "$record"
            return
        fi
        sleep 0.02
    done
    echo "curl.sh: move $1 not finished in 10 s" >&2
    return 1
}
last_run() {  # the newest run, once its recording has ended (1 s after the stage is at rest)
    local runs
    for _ in $(seq 1 100); do
        runs=$(get /runs)
        if ! echo "$runs" | grep -q '"ended_wall":null'; then
            echo "$runs" | { grep -oE '"run_id":"[^"]+"' || true; } | tail -n 1 | cut -d'"' -f4
            return
        fi
        sleep 0.1
    done
    echo "curl.sh: a run is still recording after 10 s" >&2
    return 1
}

before=$(last_run)
id=$(post /move "{\"target_um\": $target}" | field move_id)
echo "move $id to $target um:"
wait_move "$id"
id=$(post /move '{"by_um": -0.05}' | field move_id)
echo "move $id by -0.05 um:"
wait_move "$id"
get /state; echo
run=$(last_run)
[ "$run" != "$before" ] || { echo "curl.sh: no new run recorded" >&2; exit 1; }
curl -sS --fail "${auth[@]}" -o move.csv "$url/runs/$run/telemetry.csv"
echo "run $run: $(($(wc -l <move.csv) - 1)) samples at 1 kHz -> move.csv"
# Give control back, so that the page or another script can take it.
curl -sS --fail "${auth[@]}" "${lease[@]}" -X DELETE "$url/lease" >/dev/null
