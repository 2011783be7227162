"""`piezo-console serve`, `emulator` and `ioc`: the processes that run until stopped (the
console, a board's emulator, the EPICS IOC), and their arguments."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from backend.cli import common
from backend.cli.common import UsageError, in_range, load_plant, non_negative


def _console_server() -> type:
    import uvicorn

    class ConsoleServer(uvicorn.Server):
        """uvicorn's server, which says it is up only once it serves with its own signal
        handlers in place, and stops at once if it was asked to while the console started."""

        def __init__(self, config: uvicorn.Config, announce: Any, asked: list[int]) -> None:
            super().__init__(config)
            self._announce = announce
            self._asked = asked  # signals that came before uvicorn's handlers were in place

        async def startup(self, sockets: Any = None) -> None:
            await super().startup(sockets)
            if self._asked:
                self.should_exit = True
            elif self.started and not self.should_exit:
                self._announce()

    return ConsoleServer


def serve(args: argparse.Namespace) -> int:
    import ipaddress
    import signal
    import socket

    import uvicorn

    from backend.api.app import Settings, create_app
    from backend.api.hub import PING_INTERVAL_S, PING_TIMEOUT_S
    from backend.api.wsinput import MAX_FRAME_BYTES
    from backend.runtime.console_config import (
        AxisSpec,
        ConfigError,
        load_console_config,
        load_store_settings,
    )
    from backend.runtime.loopproc import LoopStartError
    from backend.runtime.recorder import Retention
    from backend.runtime.service import ConsoleService
    from backend.runtime.store import StoreError, StoreSpec

    # A SIGTERM or Ctrl-C while the console starts is kept and honoured once uvicorn runs, with
    # a clean shutdown (a placeholder that swallowed it left a server running that its
    # supervisor had asked to stop: 1 in 3 quick starts and stops waited for the SIGKILL).
    asked_to_stop: list[int] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _frame: asked_to_stop.append(signum))
    token = common.token(args.token)
    try:
        loopback = ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        loopback = args.host == "localhost"
    if not loopback and token is None:
        raise UsageError(
            f"--host {args.host} is not a loopback address: set a token "
            "(--token or PIEZO_CONSOLE_TOKEN) before serving on a network"
        )
    in_range("--port", args.port, 0, 65535)
    if args.horizon_ms is not None:
        from backend.runtime.commands import HORIZON_MS

        if problem := HORIZON_MS.problem("--horizon-ms", args.horizon_ms):
            raise UsageError(problem)
    if not 0 <= args.rt_priority <= 99:
        raise UsageError(f"--rt-priority must be 0..99 (0: do not ask), got {args.rt_priority}")
    try:
        if args.config is not None:
            given = [f"--{k}" for k in ("stage", "plant") if getattr(args, k) is not None]
            if given:
                raise ConfigError(
                    f"{' and '.join(given)} with --config: give each axis's stage and plant "
                    "in the config file"
                )
            axes = load_console_config(args.config, horizon_ms=args.horizon_ms)
            stored = load_store_settings(args.config)
        else:
            stored = {}
            axes = [
                AxisSpec.build(
                    "x",
                    args.stage or "sim",
                    args.plant,
                    args.seed,
                    args.horizon_ms,
                    where="--",
                    profile_path=args.profile,
                )
            ]
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    data_dir, whence = common.data_dir(args.data_dir)
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{whence} {data_dir}: {exc.strerror}") from None
    family = socket.AF_INET6 if ":" in args.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    # Accepted connections inherit this: a fixed 256 KiB send buffer instead of autotuning up to
    # 4 MiB, so a telemetry client that stops reading holds about a second of stale samples in
    # the kernel, not twenty, and the hub's bounded queue (oldest dropped) takes over from there.
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 256 * 1024)
    try:
        sock.bind((args.host, args.port))
    except OSError as exc:
        raise UsageError(f"cannot listen on {args.host}:{args.port}: {exc.strerror}") from None
    store_url = common.store_url(args.store) or stored.get("url")
    keep_mb = args.keep_mb if args.keep_mb is not None else stored.get("keep_mb", 0.0)
    keep_days = args.keep_days if args.keep_days is not None else stored.get("keep_days", 0.0)
    try:
        service = ConsoleService(
            axes,
            data_dir,
            rt_priority=args.rt_priority or None,
            retention=Retention(
                max_bytes=round(keep_mb * 1e6) if keep_mb else None,
                max_age_s=keep_days * 86_400.0 if keep_days else None,
            ),
            store=StoreSpec(store_url, args.console_name or stored.get("console_name")),
        )
    except StoreError as exc:
        sock.close()
        raise UsageError(f"the store cannot be used: {exc}") from None
    try:
        service.start()
    except LoopStartError as exc:
        sock.close()
        service.close()
        raise UsageError(str(exc)) from None
    sock.listen(128)
    port = sock.getsockname()[1]
    app = create_app(
        Settings(token=token, public_read=args.public_read, viser=not args.no_viser), service
    )
    host = f"[{args.host}]" if family == socket.AF_INET6 else args.host

    def stage_text(spec: AxisSpec) -> str:
        return "simulator" if spec.stage.simulated else service.ready[spec.name].stage_url

    config = uvicorn.Config(
        app,
        log_level="warning",
        lifespan="on",
        # The keepalive bounds what a telemetry reader that does not acknowledge can have
        # unread in its connection (backend.api.hub).
        ws_ping_interval=PING_INTERVAL_S,
        ws_ping_timeout=PING_TIMEOUT_S,
        ws_max_size=MAX_FRAME_BYTES,  # a larger frame closes its socket with 1009
        h11_max_incomplete_event_size=32 * 1024,
    )

    def announce() -> None:
        """The start-up lines, once the server answers with its own signal handlers (a
        supervisor that waits for them may stop it at once)."""
        stages = (
            f"stage: {stage_text(axes[0])}"
            if len(axes) == 1
            else "axes: " + ", ".join(f"{a.name} ({stage_text(a)})" for a in axes)
        )
        print(
            f"piezo-console: console at http://{host}:{port}/  (API /api/v1, docs /docs; "
            f"{stages}; data: {data_dir}; index: {service.recorder.store.where})",
            flush=True,
        )
        for spec in axes:
            ready = service.ready[spec.name]
            board = ""
            if not spec.stage.simulated:
                board = (
                    f"; the board runs on its own clock, {ready.horizon_ticks} ms of commands ahead"
                    if ready.board_realtime
                    else "; the board runs in lockstep"
                )
            print(
                f"piezo-console: axis {spec.name}: control loop in process {ready.pid}, "
                f"{ready.realtime_text}{board}",
                flush=True,
            )

    # uvicorn shuts down cleanly on SIGTERM/SIGINT, then re-raises the signal against the
    # handlers it found: the ones above, so the clean shutdown ends in exit status 0.
    _console_server()(config, announce, asked_to_stop).run(sockets=[sock])
    print("piezo-console: stopped, drives at zero", flush=True)
    return 0


def emulator(args: argparse.Namespace) -> int:
    from backend.hardware import rtsched

    rtsched.one_blas_thread()  # before numpy loads: the board keeps a clock at SCHED_FIFO
    from backend.hardware import board, emulator

    params = load_plant(args.plant)
    in_range("--port", args.port, 0, 65535)
    in_range("--watchdog-ms", args.watchdog_ms, 10, 60_000)
    try:
        faults = [board.parse_fault(f) for f in args.fault]
    except ValueError as exc:
        raise UsageError(f"--fault {exc}") from None
    try:
        return emulator.run(
            params,
            args.host,
            args.port,
            realtime=args.realtime,
            serial=args.serial,
            faults=faults,
            watchdog_s=args.watchdog_ms / 1e3,
            seed=args.seed,
        )
    except OSError as exc:
        raise UsageError(f"cannot listen on {args.host}:{args.port}: {exc.strerror}") from None


def ioc(args: argparse.Namespace) -> int:
    import asyncio
    import ipaddress

    if not args.prefix or any(c.isspace() for c in args.prefix) or len(args.prefix) > 32:
        raise UsageError(f"--prefix must be 1..32 characters without spaces, got {args.prefix!r}")
    if not args.console.startswith(("http://", "https://")):
        raise UsageError(f"--console must be an http(s):// URL, got {args.console!r}")
    interfaces = args.interfaces or ["127.0.0.1"]
    for address in interfaces:
        try:
            ipaddress.ip_address(address)
        except ValueError:
            raise UsageError(f"--interfaces: {address!r} is not an IP address") from None
    token = common.token(args.token)
    from backend.client import ConsoleError
    from backend.ioc.server import serve

    try:
        asyncio.run(serve(args.console, args.prefix, token, interfaces, args.read_only))
    except ConsoleError as exc:
        print(f"piezo-console ioc: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"piezo-console ioc: cannot serve Channel Access: {exc}", file=sys.stderr)
        return 1
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("serve", help="the console on the simulated stage (default)")
    p.add_argument(
        "--stage", help="one axis's stage: sim (default), tcp://HOST:PORT or serial:///dev/X"
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="console.toml: several axes, one [axes.NAME] table each (stage, plant, limits, ...)",
    )
    p.add_argument("--host", default="127.0.0.1", help="listen address (default loopback)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0: any)")
    p.add_argument("--plant", metavar="FILE", help="plant parameter file (TOML)")
    p.add_argument(
        "--profile",
        metavar="FILE",
        help="a stage profile from `piezo-console commission`: the controller is built on it",
    )
    p.add_argument(
        "--data-dir",
        help="recorded runs and the audit log (default: PIEZO_CONSOLE_DATA, else the user's "
        "data directory, e.g. ~/.local/share/piezo-console)",
    )
    p.add_argument(
        "--store",
        metavar="URL",
        help="keep the index of runs, moves and the audit log in PostgreSQL "
        "(postgresql://user:password@host:port/db; or PIEZO_CONSOLE_STORE) instead of the "
        "SQLite file in the data directory; telemetry stays in the data directory",
    )
    p.add_argument(
        "--console-name",
        metavar="NAME",
        help="this console's name in a shared store (default: the host's name); consoles "
        "that share a store need names of their own",
    )
    p.add_argument(
        "--keep-mb",
        type=non_negative,
        default=None,
        metavar="MB",
        help="MB of recorded telemetry kept, oldest runs dropped first (default: console.toml's "
        "[store] keep_mb, else 0: no limit; the index of runs and moves and the audit log are "
        "always kept)",
    )
    p.add_argument(
        "--keep-days",
        type=non_negative,
        default=None,
        metavar="DAYS",
        help="days a run's telemetry is kept (default: console.toml's [store] keep_days, else "
        "0: no limit)",
    )
    p.add_argument(
        "--token", help="bearer token every request but /health needs (or PIEZO_CONSOLE_TOKEN)"
    )
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    p.add_argument("--no-viser", action="store_true", help="no 3D scene server")
    p.add_argument(
        "--public-read",
        action="store_true",
        help="with a token: let anyone read state, runs and telemetry (commands still need it)",
    )
    p.add_argument(
        "--horizon-ms",
        type=int,
        help="a board on its own clock gets this many ms of commands ahead (default 50; 100 where "
        "the loop did not get real-time priority)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=50,
        help="SCHED_FIFO priority asked for the control loop (default 50; 0: do not ask)",
    )
    p.set_defaults(run=serve)

    emu = sub.add_parser("emulator", help="serve the simulator as a controller board (TCP/pty)")
    emu.add_argument("--port", type=int, default=7700, help="TCP port (default 7700; 0: any)")
    emu.add_argument("--host", default="127.0.0.1", help="listen address (default loopback)")
    emu.add_argument("--plant", metavar="FILE", help="plant parameter file (TOML)")
    timing = emu.add_mutually_exclusive_group()
    timing.add_argument(
        "--lockstep", action="store_true", help="play the ticks each exchange asks for (default)"
    )
    timing.add_argument("--realtime", action="store_true", help="run on the wall clock")
    emu.add_argument("--serial", action="store_true", help="also serve a pty pair (serial line)")
    emu.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="NAME[=VALUE]",
        help="inject at start (repeatable): sensor_dropout, noise_burst, friction_x3, "
        "pzt_open_circuit, amplifier_overload, delay_frames=MS, drop_frames=P|N, "
        "corrupt_frames=P|N, ...",
    )
    emu.add_argument("--watchdog-ms", type=float, default=250.0, help="heartbeat timeout")
    emu.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    emu.set_defaults(run=emulator)

    io = sub.add_parser(
        "ioc", help="an EPICS Channel Access server: one motor record per axis of a console"
    )
    io.add_argument("--prefix", required=True, help="PV prefix, e.g. LAB:PZ: (axis x: LAB:PZ:x)")
    io.add_argument(
        "--console", required=True, metavar="URL", help="the console, e.g. http://127.0.0.1:8000"
    )
    io.add_argument("--token", help="the console's API token (default: PIEZO_CONSOLE_TOKEN)")
    io.add_argument(
        "--interfaces",
        nargs="+",
        metavar="ADDR",
        help="addresses to serve on (default 127.0.0.1 only; 0.0.0.0 for every interface). "
        "Port and lists as EPICS has them: EPICS_CA_SERVER_PORT (default 5064), "
        "EPICS_CAS_BEACON_ADDR_LIST, EPICS_CAS_AUTO_BEACON_ADDR_LIST; clients set "
        "EPICS_CA_ADDR_LIST and EPICS_CA_AUTO_ADDR_LIST",
    )
    io.add_argument(
        "--read-only",
        action="store_true",
        help="refuse writes to the motion PVs (VAL, TWF, limits, ...); STOP and ESTOP still work",
    )
    io.set_defaults(run=ioc)
