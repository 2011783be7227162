#!/usr/bin/env bash
# A Docker engine for the compose demo and its smoke test, on machines that have only the client.
#
#   docker/engine.sh start [DIR]   if an engine answers (DOCKER_HOST or the default socket), say so;
#                                  else start a private dockerd with its data, exec root and socket
#                                  under DIR. Prints one line, DOCKER_HOST=unix://..., for eval.
#   docker/engine.sh stop [DIR]    stop the dockerd that `start` started in DIR (nothing else).
#
# The private engine uses no bridge and no iptables: containers run with host networking (the CI
# machines must not send traffic to private-range addresses such as Docker's default bridge).
# Needs root and Debian's docker.io (`apt-get install -y docker.io docker-compose debootstrap`).
set -euo pipefail
action=${1:-start}
dir=${2:-${PIEZO_DOCKER_DIR:-/var/tmp/piezo-console-docker}}
sock="$dir/docker.sock"
pidfile="$dir/dockerd.pid"
# containerd's sockets live under the exec root and unix socket paths are short: keep it in /run.
exec_root="/run/piezo-docker-$(printf '%s' "$dir" | md5sum | cut -c1-8)"

answers() { timeout 10 docker "$@" version --format '{{.Server.Version}}' >/dev/null 2>&1; }

case "$action" in
start)
    if [ -S "$sock" ] && answers -H "unix://$sock"; then
        echo "DOCKER_HOST=unix://$sock"
        exit 0
    fi
    if answers; then
        echo "DOCKER_HOST=${DOCKER_HOST:-unix:///var/run/docker.sock}"
        exit 0
    fi
    command -v dockerd >/dev/null || {
        echo "engine.sh: no engine answers and dockerd is not installed" \
            "(apt-get install -y docker.io docker-compose debootstrap)" >&2
        exit 1
    }
    mkdir -p "$dir/data" "$exec_root"
    rm -f "$sock"
    nohup dockerd --iptables=false --ip-masq=false --bridge=none \
        --data-root "$dir/data" --exec-root "$exec_root" --pidfile "$pidfile" \
        -H "unix://$sock" >"$dir/dockerd.log" 2>&1 </dev/null &
    for _ in $(seq 1 120); do
        if [ -S "$sock" ] && answers -H "unix://$sock"; then
            echo "DOCKER_HOST=unix://$sock"
            exit 0
        fi
        sleep 0.5
    done
    echo "engine.sh: dockerd did not answer within 60 s; its log:" >&2
    tail -n 20 "$dir/dockerd.log" >&2
    exit 1
    ;;
stop)
    [ -f "$pidfile" ] || exit 0
    pid=$(cat "$pidfile")
    if kill -0 "$pid" 2>/dev/null; then
        kill -TERM "$pid"
        for _ in $(seq 1 60); do
            kill -0 "$pid" 2>/dev/null || break
            sleep 0.5
        done
        if kill -0 "$pid" 2>/dev/null; then
            echo "engine.sh: dockerd $pid ignored SIGTERM for 30 s: killing it" >&2
            kill -KILL "$pid"
        fi
    fi
    rm -f "$pidfile"
    # dockerd leaves its network namespace mounted in the exec root: unmount, then remove it.
    for ns in "$exec_root"/netns/*; do
        if mountpoint -q "$ns" 2>/dev/null; then umount "$ns" || true; fi
    done
    rm -rf "$exec_root" || true
    ;;
*)
    echo "usage: engine.sh start|stop [DIR]" >&2
    exit 2
    ;;
esac
