"""`piezo-console bench ioc`: the EPICS IOC beside the REST API, on a real console.

Starts a console (simulated stage), caproto's CA repeater and `piezo-console ioc` on loopback
ports of its own, then:

1. moves: MOVES moves by a CA put with completion on .VAL (as ophyd-async does), then the same
   targets by REST (POST /move, its record read every 2 ms until it has ended). For each: the
   time from the put (the POST) to the first actuation (the console's own received -> actuated
   latency added to when it received the command), and how long after the console's settle
   (actuation + the move's settle_s) the put completed (the REST client saw it settled);
   .RBV monitor updates per second between DMOV 1 -> 0 and 0 -> 1;
2. load: the control loop's lag (its last 65 s of ticks, from /diagnostics) over SECONDS with
   moves every half second by REST and no CA client, then as long again with 20 CA clients
   monitoring .RBV, .DMOV, .MSTA and :MODE (as camonitor would), and the updates they got.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from backend.benchmarks.harness import LEASE_HEADER, Console, Ioc, Repeater, ca_env, free_ca_port

PREFIX = "BENCH:"
TARGETS_UM = (100.0, 350.0)


class _Counter:
    """A CA monitor that counts its updates and keeps the DMOV edges' times."""

    def __init__(self, context: Any, name: str) -> None:
        (self.pv,) = context.get_pvs(name)
        self.pv.wait_for_connection(timeout=10)
        self.count = 0
        self.values: list[tuple[float, float]] = []
        self.sub = self.pv.subscribe(data_type="time")
        self.sub.add_callback(self.update)  # caproto holds it weakly: a bound method of ours

    def update(self, sub: Any, response: Any) -> None:
        self.count += 1
        self.values.append((time.monotonic(), float(response.data[0])))


def _moves_since(http: httpx.Client, since_wall: float, count: int) -> list[dict[str, Any]]:
    """The axis's moves received since then, oldest first: when the console received each (the
    index) and its received -> actuated latency (the live record)."""
    deadline = time.monotonic() + 10.0
    while True:
        moves = http.get("/api/v1/axes/x/moves", params={"since": since_wall, "limit": 1000})
        moves.raise_for_status()
        found = [m for m in moves.json() if m["received_wall"] >= since_wall]
        if len(found) >= count or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    out = []
    for past in sorted(found, key=lambda m: m["received_wall"]):
        live = http.get(f"/api/v1/axes/x/moves/{past['move_id']}").json()
        out.append({**past, "command_latency_ms": live.get("command_latency_ms")})
    return out


def _ca_moves(context: Any, count: int) -> dict[str, Any]:
    (val,) = context.get_pvs(f"{PREFIX}x.VAL")
    val.wait_for_connection(timeout=10)
    rbv = _Counter(context, f"{PREFIX}x.RBV")
    dmov = _Counter(context, f"{PREFIX}x.DMOV")
    puts: list[tuple[float, float, float]] = []  # (wall and monotonic at the put, s to done)
    for i in range(count):
        target = TARGETS_UM[i % 2]
        t_wall, t0 = time.time(), time.monotonic()
        val.write(target, wait=True, timeout=20)
        puts.append((t_wall, t0, time.monotonic() - t0))
        time.sleep(0.05)
    for c in (rbv, dmov):
        c.sub.clear()
    return {"puts": puts, "rbv_times": [t for t, _ in rbv.values]}


def _rbv_rates(ca: dict[str, Any], records: list[dict[str, Any]]) -> list[float]:
    """.RBV updates per second while the table moves: from the move's first actuation to its
    settle instant (the console then confirms the settle at rest, where .RBV changes only with
    the reading)."""
    times = np.array(ca["rbv_times"])
    rates = []
    for (wall, mono, seen), record in zip(ca["puts"], records, strict=False):
        t = _timing(wall, seen, record)
        if t is None or t["settle_s"] <= 0.0:
            continue
        start = mono + t["to_actuation_ms"] / 1e3
        n = int(np.count_nonzero((times >= start) & (times <= start + t["settle_s"])))
        rates.append(n / t["settle_s"])
    return rates


def _rest_moves(http: httpx.Client, count: int) -> list[tuple[float, float, str]]:
    out = []
    for i in range(count):
        target = TARGETS_UM[i % 2]
        t_wall, t0 = time.time(), time.monotonic()
        r = http.post("/api/v1/axes/x/move", json={"target_um": target})
        r.raise_for_status()
        move_id = r.json()["move_id"]
        while True:
            record = http.get(f"/api/v1/axes/x/moves/{move_id}").json()
            if record["status"] not in ("queued", "moving"):
                break
            time.sleep(0.002)
        out.append((t_wall, time.monotonic() - t0, move_id))
        time.sleep(0.05)
    return out


def _timing(put_wall: float, seen_s: float, record: dict[str, Any]) -> dict[str, float] | None:
    metrics = record.get("metrics") or {}
    latency_ms = record.get("command_latency_ms")
    settle = metrics.get("settle_s")
    if latency_ms is None or settle is None:
        return None
    actuated = record["received_wall"] + latency_ms / 1e3
    return {
        "to_actuation_ms": (actuated - put_wall) * 1e3,
        "after_settle_ms": (put_wall + seen_s - (actuated + settle)) * 1e3,
        "settle_s": float(settle),
    }


def _lag(http: httpx.Client) -> dict[str, float]:
    d = http.get("/api/v1/axes/x/diagnostics").json()
    return {k: float(d[k]) for k in ("lag_median_ms", "lag_p99_ms", "lag_max_ms")}


def _load(http: httpx.Client, seconds: float, clients: list[Any]) -> dict[str, Any]:
    """Moves every half second by REST for `seconds`; the loop's lag at the end."""
    rng = np.random.default_rng(3)
    counters = []
    for context in clients:
        counters += [
            _Counter(context, f"{PREFIX}x{field}") for field in (".RBV", ".DMOV", ".MSTA", ":MODE")
        ]
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        http.post("/api/v1/axes/x/move", json={"target_um": float(rng.uniform(50.0, 450.0))})
        time.sleep(0.5)
    lag = _lag(http)
    updates = sum(c.count for c in counters)
    for c in counters:
        c.sub.clear()
    return {**lag, "ca_updates_per_s": updates / seconds, "ca_clients": len(clients)}


def _stats(values: list[float]) -> dict[str, float]:
    a = np.array(values) if values else np.full(1, np.nan)
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def run_bench(moves: int = 20, seconds: float = 66.0, clients: int = 20) -> dict[str, Any]:
    env = ca_env(free_ca_port())
    saved = dict(os.environ)
    os.environ.update({k: v for k, v in env.items() if k.startswith("EPICS_")})
    from caproto.threading.client import Context

    with tempfile.TemporaryDirectory() as tmp:
        repeater = Repeater(env)
        console = Console(Path(tmp) / "data", "--no-viser")
        ioc = Ioc(PREFIX, console.base_url, env)
        contexts: list[Any] = []
        try:
            context = Context()
            contexts.append(context)
            since = time.time()
            ca = _ca_moves(context, moves)
            with httpx.Client(base_url=console.base_url, timeout=10.0) as http:
                ca_records = _moves_since(http, since, moves)
            # the IOC holds the lease now; REST takes it over, as an operator would
            with httpx.Client(base_url=console.base_url, timeout=10.0) as http:
                lease = http.post("/api/v1/lease/takeover").json()["lease_token"]
                http.headers[LEASE_HEADER] = lease
                since = time.time()
                rest = _rest_moves(http, moves)
                rest_records = {m["move_id"]: m for m in _moves_since(http, since, moves)}
                idle = _load(http, seconds, [])
                for _ in range(clients):
                    contexts.append(Context())
                loaded = _load(http, seconds, contexts[1:])
        finally:
            for c in contexts:
                threading.Thread(target=c.disconnect, daemon=True).start()
            ioc.terminate()
            console.terminate()
            repeater.terminate()
            os.environ.clear()
            os.environ.update(saved)
    ca_t = [
        t
        for (wall, _, seen), rec in zip(ca["puts"], ca_records, strict=False)
        if (t := _timing(wall, seen, rec)) is not None
    ]
    rest_t = [
        t for wall, seen, mid in rest if (t := _timing(wall, seen, rest_records[mid])) is not None
    ]
    return {
        "moves": moves,
        "ca": {
            "timed": len(ca_t),
            "put_to_actuation_ms": _stats([t["to_actuation_ms"] for t in ca_t]),
            "completion_after_settle_ms": _stats([t["after_settle_ms"] for t in ca_t]),
            "settle_s": _stats([t["settle_s"] for t in ca_t]),
            "rbv_updates_per_s_moving": _stats(_rbv_rates(ca, ca_records)),
        },
        "rest": {
            "timed": len(rest_t),
            "post_to_actuation_ms": _stats([t["to_actuation_ms"] for t in rest_t]),
            "seen_after_settle_ms": _stats([t["after_settle_ms"] for t in rest_t]),
            "settle_s": _stats([t["settle_s"] for t in rest_t]),
        },
        # the put's completion beside the REST client's view of the same kind of move (the
        # console's confirmation dwell cancels out)
        "put_completion_minus_rest_ms": float(
            np.median([t["after_settle_ms"] for t in ca_t])
            - np.median([t["after_settle_ms"] for t in rest_t])
        ),
        "load_seconds": seconds,
        "loop_lag_no_ca_clients": idle,
        "loop_lag_with_ca_clients": loaded,
    }


def format_table(r: dict[str, Any]) -> str:
    ca, rest = r["ca"], r["rest"]
    ca_after, rest_after = ca["completion_after_settle_ms"], rest["seen_after_settle_ms"]
    rbv = ca["rbv_updates_per_s_moving"]
    idle, loaded = r["loop_lag_no_ca_clients"], r["loop_lag_with_ca_clients"]
    return "\n".join(
        [
            f"bench ioc: {r['moves']} moves each way (100 <-> 350 um), simulated stage",
            f"  CA put to first actuation: median {ca['put_to_actuation_ms']['median']:.2f} ms, "
            f"p95 {ca['put_to_actuation_ms']['p95']:.2f} ms "
            f"(REST POST: {rest['post_to_actuation_ms']['median']:.2f} / "
            f"{rest['post_to_actuation_ms']['p95']:.2f} ms)",
            f"  after the console's settle instant (actuation + settle_s; the console confirms a "
            f"settle after a dwell): the CA put completed {ca_after['median']:.1f} ms (p95 "
            f"{ca_after['p95']:.1f}), a REST client reading the move every 2 ms saw it ended "
            f"{rest_after['median']:.1f} ms (p95 {rest_after['p95']:.1f}) after: the put "
            f"{r['put_completion_minus_rest_ms']:+.1f} ms beside REST [<= 20]",
            f"  settle time: CA moves median {ca['settle_s']['median']:.3f} s, REST moves "
            f"{rest['settle_s']['median']:.3f} s",
            f"  .RBV while moving (actuation to settle): median {rbv['median']:.0f} "
            f"updates/s, lowest {rbv['min']:.0f} [>= 100]",
            f"  loop lag, moves every 0.5 s over {r['load_seconds']:.0f} s: no CA client p99 "
            f"{idle['lag_p99_ms']:.2f} ms, max {idle['lag_max_ms']:.1f} ms; with "
            f"{loaded['ca_clients']} CA clients (RBV, DMOV, MSTA, MODE each) p99 "
            f"{loaded['lag_p99_ms']:.2f} ms, max {loaded['lag_max_ms']:.1f} ms, "
            f"{loaded['ca_updates_per_s']:.0f} updates/s delivered",
        ]
    )
