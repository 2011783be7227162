"""`piezo-console`: the command line of the console (benchmarks, scenarios, server).

Bad arguments exit with status 2 and one line on stderr, before anything is written.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn


class _Parser(argparse.ArgumentParser):
    """argparse, but errors are one line: 'piezo-console: error: ...'."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"piezo-console: error: {message}\n")


# The environment variables the console reads, each the fallback of a flag: read here only.
DATA_ENV = "PIEZO_CONSOLE_DATA"
TOKEN_ENV = "PIEZO_CONSOLE_TOKEN"
STORE_ENV = "PIEZO_CONSOLE_STORE"


def _token(flag: str | None = None) -> str | None:
    """The API token: the flag's, else PIEZO_CONSOLE_TOKEN's; "" is no token."""
    return flag or os.environ.get(TOKEN_ENV) or None


def _data_dir(given: str | None) -> tuple[Path, str]:
    """Where the console keeps its data, and what said so: --data-dir, else PIEZO_CONSOLE_DATA,
    else the platform's user data directory (never the directory the server was started in)."""
    if given:
        return Path(given).expanduser().resolve(), "--data-dir"
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env).expanduser().resolve(), DATA_ENV
    import platformdirs

    return Path(platformdirs.user_data_dir("piezo-console", appauthor=False)), "data directory"


def _print_json_or_table(result: dict[str, Any], as_json: bool, table: str) -> None:
    if as_json:
        print(json.dumps(result, indent=2, default=float))
    else:
        print(table)


def _bench_sim(args: argparse.Namespace) -> int:
    from backend.hardware.sim_stage import benchmark_simulator

    result = benchmark_simulator(radau=not args.no_reference, lsoda_rtol=args.lsoda_rtol)
    lines = [
        f"pattern: {result['pattern']}",
        f"  simulated {result['sim_time_s']:.1f} s in {result['wall_time_s'] * 1e3:.1f} ms "
        f"(median of 5): {result['real_time_factor']:.0f}x real time  [issue: >= 100x]",
    ]
    if "lsoda" in result:
        ls = result["lsoda"]
        lines += [
            f"  solve_ivp LSODA (rtol {ls['rtol']:g}, atol {ls['atol']:g}, split at input "
            f"corners): {ls['wall_time_s']:.2f} s; its end position differs from ours by "
            f"{ls['pattern_difference_nm']:.3f} nm",
            f"  speed-up over LSODA: {result['speedup_over_lsoda']:.0f}x  [issue: >= 20x]",
            "accuracy against solve_ivp Radau (rtol 1e-10), table position:      ours      LSODA",
        ]
        lines += [
            f"  {a['case']:<36} {a['error_nm']:8.4f} nm {a['lsoda_error_nm']:8.4f} nm"
            f"   (X = {a['table_position_um']:.4f} um)"
            for a in result["accuracy_vs_radau"]
        ]
        lines.append(
            f"  worst error: ours {result['worst_error_nm']:.4f} nm, LSODA "
            f"{result['lsoda_worst_error_nm']:.4f} nm  [issue: <= 1 nm]"
        )
    _print_json_or_table(result, args.json, "\n".join(lines))
    return 0


class _UsageError(Exception):
    """Bad input found after parsing (a plant file, a value): exit status 2, one line."""


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}: must be 0 or more (0: no limit)")
    return value


def _load_plant(path: str | None) -> Any:
    from backend.hardware.sim_stage import PlantError, load_plant

    try:
        return load_plant(path)
    except PlantError as exc:
        raise _UsageError(f"--plant {path}: {exc}") from None


def _identify(args: argparse.Namespace) -> int:
    from backend.scenario.identify import identify

    params = _load_plant(args.plant)
    result = identify(
        params, seed=args.seed, current_noise_a=None if params.current_noise_a > 0 else 2e-3
    )
    lines = [
        "VCM identification (paper Sec. VI.A): shaft alone, multisine voltage, RLS",
        f"  {'parameter':<28} {'identified':>12} {'true':>12} {'error':>8}",
    ]
    for key, value in result["identified"].items():
        lines.append(
            f"  {key:<28} {value:12.6g} {result['true'][key]:12.6g} "
            f"{100 * result['relative_error'][key]:7.3f}%"
        )
    worst = max(result["relative_error"].values())
    lines.append(f"  worst relative error {100 * worst:.3f}%  [issue: <= 2%]")
    _print_json_or_table(result, args.json, "\n".join(lines))
    return 0


def _load_profile_model(path: str | None) -> Any:
    from backend.control.stage_profile import ProfileError, load_profile, model_from_profile

    if path is None:
        return None
    try:
        return model_from_profile(load_profile(path))
    except ProfileError as exc:
        raise _UsageError(f"--profile: {exc}") from None


def _commission_live(args: argparse.Namespace) -> int:
    """Commission an axis of a running console (`--url`): the console runs the job; progress
    is printed as each fit comes; Ctrl-C cancels it (drives to zero, the model before kept)."""
    from backend.client import ConsoleClient, ConsoleError

    for flag, value in (
        ("--plant", args.plant),
        ("--out", args.out),
        ("--data-dir", args.data_dir),
    ):
        if value is not None:
            raise _UsageError(
                f"{flag} is for a simulated stage; with --url the console writes the profile "
                "in its own data directory"
            )
    token = _token()
    client = ConsoleClient(args.url, token=token, client_id="piezo-console commission")
    calls = client.axis(args.axis) if args.axis else client
    try:
        client.acquire()
        job = calls.commission(wait=False)
        shown = 0
        while job["state"] == "running":
            time.sleep(0.25)
            job = calls.commission_status()
            for step in job["steps"][shown:]:
                values = ", ".join(
                    f"{k} {m['value']:.4g} +/- {m['uncertainty']:.2g} {m['unit']}"
                    + (" (nominal)" if m.get("source", "measured") != "measured" else "")
                    for k, m in step["values"].items()
                )
                print(f"  {step['step']}: {values}", file=sys.stderr, flush=True)
            shown = len(job["steps"])
    except KeyboardInterrupt:
        calls.commission_cancel()
        print("piezo-console: commissioning cancelled", file=sys.stderr)
        return 1
    except ConsoleError as exc:
        print(f"piezo-console: {exc}", file=sys.stderr)
        return 1
    finally:
        client.close()
    _print_json_or_table(job, args.json, f"{job['state']}: {job['message']}")
    return 0 if job["state"] == "done" else 1


def _commission(args: argparse.Namespace) -> int:
    if args.url is not None:
        return _commission_live(args)
    if args.axis is not None:
        raise _UsageError("--axis names an axis of a running console: give --url too")
    from backend.control.commissioning import CommissioningError
    from backend.scenario.commission import commission_plant

    params = _load_plant(args.plant)
    if args.out is not None:
        out = Path(args.out)
    else:
        data_dir, _whence = _data_dir(args.data_dir)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        stem = Path(args.plant).stem if args.plant else "sim"
        out = data_dir / "profiles" / f"{stem}-{stamp}.toml"
    if out.exists() and not args.force:
        raise _UsageError(f"--out {out}: exists (give --force to replace it)")
    if not out.parent.is_dir():
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise _UsageError(f"--out {out}: {exc.strerror}") from None

    def say(step: str, values: dict[str, Any]) -> None:
        shown = ", ".join(
            f"{k} {m.value:.4g} +/- {m.uncertainty:.2g} {m.unit}"
            + (" (nominal)" if m.source != "measured" else "")
            for k, m in values.items()
        )
        print(f"  {step}: {shown}", file=sys.stderr, flush=True)

    name = f"simulator, plant {args.plant}" if args.plant else "simulator, the reference plant"
    try:
        profile = commission_plant(params, args.seed, stage_name=name, progress=say)
    except CommissioningError as exc:
        print(f"piezo-console: commissioning failed, nothing written: {exc}", file=sys.stderr)
        return 1
    profile.save(out)
    v = profile.validation
    lines = [
        f"commissioned {name} in {profile.stage_time_s:.1f} s of stage time; profile: {out}",
        f"  validation, {v['moves']} random moves: nominal model median "
        f"{v['nominal_median_s']:.3f} s "
        f"({v['nominal_settled']} settled), commissioned {v['commissioned_median_s']:.3f} s "
        f"({v['commissioned_settled']} settled): the controller uses the "
        f"{profile.model} model",
    ]
    lines += [
        f"  {k:<40} {m.value:12.5g} +/- {m.uncertainty:<10.2g} {m.unit}"
        + (f"  (nominal: {m.reason})" if m.source != "measured" else "")
        for k, m in profile.measured.items()
    ]
    result = {
        "profile": str(out),
        "stage_time_s": profile.stage_time_s,
        "model": profile.model,
        "validation": v,
        "measured": {k: m.as_dict() for k, m in profile.measured.items()},
    }
    _print_json_or_table(result, args.json, "\n".join(lines))
    return 0


def _bench_commission(args: argparse.Namespace) -> int:
    from backend.scenario.commission import format_table, run_bench

    if not 5 <= args.count <= 1000:
        raise _UsageError(f"--count must be 5..1000, got {args.count}")

    def say(what: str) -> None:
        print(f"  ... {what}", file=sys.stderr, flush=True)

    if args.family is not None and not 1 <= args.family <= 1000:
        raise _UsageError(f"--family must be 1..1000 stages, got {args.family}")
    try:
        result = run_bench(
            args.count, args.seed, progress=say, only=args.plant or None, family=args.family
        )
    except ValueError as exc:
        raise _UsageError(f"--plant: {exc}") from None
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _bench_jog(args: argparse.Namespace) -> int:
    from backend.scenario.jog import format_table, run_bench

    if not 1 <= args.seeds <= 100:
        raise _UsageError(f"--seeds must be 1..100, got {args.seeds}")
    result = run_bench(args.seeds)
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _bench_control(args: argparse.Namespace) -> int:
    from backend.scenario.bench import format_table, run_bench

    def say(what: str) -> None:
        print(f"  ... {what}", file=sys.stderr, flush=True)

    result = run_bench(args.random_count, args.robust_count, progress=say)
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _bench_limit(args: argparse.Namespace) -> int:
    from backend.scenario.limit import format_table, run_limit

    if not 1 <= args.random_count <= 10_000:
        raise _UsageError(f"--random-count must be 1..10000, got {args.random_count}")
    plant = _load_plant(args.plant)
    model = _load_profile_model(args.profile)

    def say(what: str) -> None:
        print(f"  ... {what}", file=sys.stderr, flush=True)

    result = run_limit(plant, model, args.random_count, args.seed, progress=say)
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _bench_server(args: argparse.Namespace) -> int:
    from backend.benchmarks.server import format_table, run_bench

    if not 1 <= args.clients <= 200 or not 5 <= args.seconds <= 3600:
        raise _UsageError("--clients must be 1..200 and --seconds 5..3600")
    if not 1 <= args.axes <= 8:
        raise _UsageError(f"--axes must be 1..8, got {args.axes}")
    if not 0 <= args.idle_seconds <= 600:
        raise _UsageError(f"--idle-seconds must be 0..600, got {args.idle_seconds}")
    result = run_bench(args.clients, args.seconds, idle_s=args.idle_seconds, axes=args.axes)
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _bench_console(args: argparse.Namespace) -> int:
    from backend.benchmarks.console import format_table, run_bench

    if not 5 <= args.seconds <= 3600:
        raise _UsageError(f"--seconds must be 5..3600, got {args.seconds:g}")
    try:
        result = run_bench(args.seconds, scene=not args.no_scene)
    except RuntimeError as exc:
        raise _UsageError(str(exc)) from None
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _scenario(args: argparse.Namespace) -> int:
    from backend.scenario import command

    params = _load_plant(args.plant)
    try:
        command.check_controller(args.controller)
        plan = command.plan(
            args.scenario,
            params,
            count=args.count,
            seed=args.seed,
            targets_um=args.targets,
            window_s=args.window_s,
            start_um=args.start_um,
        )
        out = command.prepare_out(args.out)
    except command.ScenarioError as exc:
        raise _UsageError(str(exc)) from None
    model = _load_profile_model(args.profile)
    result = command.execute(plan, args.controller, params, seed=args.seed or 0, model=model)
    if out is not None:
        command.write_outputs(
            result, out, f"{args.scenario} scenario, {args.controller} controller"
        )
    _print_json_or_table(
        command.as_json(result, args.scenario), args.json, command.table(result, args.scenario)
    )
    return 0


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


def _serve(args: argparse.Namespace) -> int:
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
    token = _token(args.token)
    try:
        loopback = ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        loopback = args.host == "localhost"
    if not loopback and token is None:
        raise _UsageError(
            f"--host {args.host} is not a loopback address: set a token "
            "(--token or PIEZO_CONSOLE_TOKEN) before serving on a network"
        )
    if not 0 <= args.port <= 65535:
        raise _UsageError(f"--port must be 0..65535, got {args.port}")
    if args.horizon_ms is not None:
        from backend.runtime.commands import HORIZON_MS

        if problem := HORIZON_MS.problem("--horizon-ms", args.horizon_ms):
            raise _UsageError(problem)
    if not 0 <= args.rt_priority <= 99:
        raise _UsageError(f"--rt-priority must be 0..99 (0: do not ask), got {args.rt_priority}")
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
        raise _UsageError(str(exc)) from None
    data_dir, whence = _data_dir(args.data_dir)
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _UsageError(f"{whence} {data_dir}: {exc.strerror}") from None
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
        raise _UsageError(f"cannot listen on {args.host}:{args.port}: {exc.strerror}") from None
    store_url = args.store or os.environ.get(STORE_ENV) or stored.get("url")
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
        raise _UsageError(f"the store cannot be used: {exc}") from None
    try:
        service.start()
    except LoopStartError as exc:
        sock.close()
        service.close()
        raise _UsageError(str(exc)) from None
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


def _emulator(args: argparse.Namespace) -> int:
    from backend.hardware import rtsched

    rtsched.one_blas_thread()  # before numpy loads: the board keeps a clock at SCHED_FIFO
    from backend.hardware import emulator

    params = _load_plant(args.plant)
    if not 0 <= args.port <= 65535:
        raise _UsageError(f"--port must be 0..65535, got {args.port}")
    if not 0.01 <= args.watchdog_ms / 1e3 <= 60:
        raise _UsageError("--watchdog-ms must be 10..60000")
    try:
        faults = [emulator.parse_fault(f) for f in args.fault]
    except ValueError as exc:
        raise _UsageError(f"--fault {exc}") from None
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
        raise _UsageError(f"cannot listen on {args.host}:{args.port}: {exc.strerror}") from None


def _ioc(args: argparse.Namespace) -> int:
    import asyncio
    import ipaddress

    if not args.prefix or any(c.isspace() for c in args.prefix) or len(args.prefix) > 32:
        raise _UsageError(f"--prefix must be 1..32 characters without spaces, got {args.prefix!r}")
    if not args.console.startswith(("http://", "https://")):
        raise _UsageError(f"--console must be an http(s):// URL, got {args.console!r}")
    interfaces = args.interfaces or ["127.0.0.1"]
    for address in interfaces:
        try:
            ipaddress.ip_address(address)
        except ValueError:
            raise _UsageError(f"--interfaces: {address!r} is not an IP address") from None
    token = _token(args.token)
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


def _bench_ioc(args: argparse.Namespace) -> int:
    from backend.benchmarks.ioc import format_table, run_bench

    if not 2 <= args.moves <= 1000:
        raise _UsageError(f"--moves must be 2..1000, got {args.moves}")
    if not 5 <= args.seconds <= 3600:
        raise _UsageError(f"--seconds must be 5..3600, got {args.seconds:g}")
    if not 0 <= args.clients <= 200:
        raise _UsageError(f"--clients must be 0..200, got {args.clients}")
    result = run_bench(args.moves, args.seconds, args.clients)
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _bench_device(args: argparse.Namespace) -> int:
    from backend.benchmarks.device import format_table, run_bench

    if not 1 <= args.seconds <= 3600:
        raise _UsageError("--seconds must be 1..3600")
    result = run_bench(args.seconds, args.latency_seconds)
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _bench_store(args: argparse.Namespace) -> int:
    from backend.benchmarks.store import format_table, run_bench

    if not 1 <= args.axes <= 8:
        raise _UsageError("--axes must be 1..8")
    if not 1_000 <= args.moves <= 10_000_000:
        raise _UsageError("--moves must be 1000..10000000")
    if not 0.01 <= args.telemetry_gb <= 100:
        raise _UsageError("--telemetry-gb must be 0.01..100")
    result = run_bench(args.axes, args.moves, args.telemetry_gb)
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _bench_soak(args: argparse.Namespace) -> int:
    from backend.benchmarks.soak import format_table, run_bench

    if not 0.5 <= args.minutes <= 1440:
        raise _UsageError("--minutes must be 0.5..1440")
    if not 0 <= args.clients <= 200:
        raise _UsageError("--clients must be 0..200")
    result = run_bench(args.minutes, args.clients)
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _bench_realtime(args: argparse.Namespace) -> int:
    from backend.benchmarks.realtime import format_table, run_bench

    if not 0.1 <= args.minutes <= 600:
        raise _UsageError(f"--minutes must be 0.1..600, got {args.minutes:g}")
    if not 0 <= args.hogs <= 64 or not 0 <= args.clients <= 200:
        raise _UsageError("--hogs must be 0..64 and --clients 0..200")
    if not 1 <= args.axes <= 8:
        raise _UsageError(f"--axes must be 1..8, got {args.axes}")
    if args.horizon_ms is not None:
        from backend.runtime.commands import HORIZON_MS

        if problem := HORIZON_MS.problem("--horizon-ms", args.horizon_ms):
            raise _UsageError(problem)
    if args.url is not None:
        from backend.benchmarks.realtime import run_against

        token = _token(args.token)
        result = run_against(args.url, args.minutes, args.clients, args.hogs, token)
    else:
        result = run_bench(
            args.minutes, args.clients, args.hogs, args.lockstep_moves, args.axes, args.horizon_ms
        )
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def _latency(args: argparse.Namespace) -> int:
    from backend.benchmarks.latency import format_table, run_latency

    if not 2 <= args.seconds <= 3600:
        raise _UsageError(f"--seconds must be 2..3600, got {args.seconds:g}")
    result = run_latency(args.seconds)
    _print_json_or_table(result, args.json, format_table(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="piezo-console", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    bench = sub.add_parser("bench", help="measure the figures the issues ask for")
    bench_sub = bench.add_subparsers(dest="what", required=True, parser_class=_Parser)
    b_sim = bench_sub.add_parser("sim", help="simulator speed and accuracy against scipy")
    b_sim.add_argument("--json", action="store_true", help="print one JSON object")
    b_sim.add_argument(
        "--no-reference",
        action="store_true",
        help="skip the scipy reference integrations (speed only)",
    )
    b_sim.add_argument(
        "--lsoda-rtol",
        type=float,
        default=1e-6,
        help="LSODA relative tolerance for the comparison (default 1e-6)",
    )
    b_sim.set_defaults(run=_bench_sim)

    serve = sub.add_parser("serve", help="the console on the simulated stage (default)")
    serve.add_argument(
        "--stage", help="one axis's stage: sim (default), tcp://HOST:PORT or serial:///dev/X"
    )
    serve.add_argument(
        "--config",
        metavar="FILE",
        help="console.toml: several axes, one [axes.NAME] table each (stage, plant, limits, ...)",
    )
    serve.add_argument("--host", default="127.0.0.1", help="listen address (default loopback)")
    serve.add_argument("--port", type=int, default=8000, help="port (default 8000; 0: any)")
    serve.add_argument("--plant", metavar="FILE", help="plant parameter file (TOML)")
    serve.add_argument(
        "--profile",
        metavar="FILE",
        help="a stage profile from `piezo-console commission`: the controller is built on it",
    )
    serve.add_argument(
        "--data-dir",
        help="recorded runs and the audit log (default: PIEZO_CONSOLE_DATA, else the user's "
        "data directory, e.g. ~/.local/share/piezo-console)",
    )
    serve.add_argument(
        "--store",
        metavar="URL",
        help="keep the index of runs, moves and the audit log in PostgreSQL "
        "(postgresql://user:password@host:port/db; or PIEZO_CONSOLE_STORE) instead of the "
        "SQLite file in the data directory; telemetry stays in the data directory",
    )
    serve.add_argument(
        "--console-name",
        metavar="NAME",
        help="this console's name in a shared store (default: the host's name); consoles "
        "that share a store need names of their own",
    )
    serve.add_argument(
        "--keep-mb",
        type=_non_negative,
        default=None,
        metavar="MB",
        help="MB of recorded telemetry kept, oldest runs dropped first (default: console.toml's "
        "[store] keep_mb, else 0: no limit; the index of runs and moves and the audit log are "
        "always kept)",
    )
    serve.add_argument(
        "--keep-days",
        type=_non_negative,
        default=None,
        metavar="DAYS",
        help="days a run's telemetry is kept (default: console.toml's [store] keep_days, else "
        "0: no limit)",
    )
    serve.add_argument(
        "--token", help="bearer token every request but /health needs (or PIEZO_CONSOLE_TOKEN)"
    )
    serve.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    serve.add_argument("--no-viser", action="store_true", help="no 3D scene server")
    serve.add_argument(
        "--public-read",
        action="store_true",
        help="with a token: let anyone read state, runs and telemetry (commands still need it)",
    )
    serve.add_argument(
        "--horizon-ms",
        type=int,
        help="a board on its own clock gets this many ms of commands ahead (default 50; 100 where "
        "the loop did not get real-time priority)",
    )
    serve.add_argument(
        "--rt-priority",
        type=int,
        default=50,
        help="SCHED_FIFO priority asked for the control loop (default 50; 0: do not ask)",
    )
    serve.set_defaults(run=_serve)

    scen = sub.add_parser(
        "scenario",
        help="run a scenario in simulated time (settle time to the tolerance, final error)",
    )
    scen.add_argument("scenario", help="paper, random or moves")
    scen.add_argument("--plant", metavar="FILE", help="plant parameter file (TOML)")
    scen.add_argument("--controller", default="hybrid", help="hybrid (default), paper or pid")
    scen.add_argument("--count", type=int, help="random: number of moves (default 20)")
    scen.add_argument("--seed", type=int, help="random: target seed (default 0); also noise")
    scen.add_argument("--targets", metavar="UM,UM,...", help="moves: targets in um")
    scen.add_argument("--start-um", type=float, help="moves: start position (default 0 um)")
    scen.add_argument("--window-s", type=float, help="seconds per move (default 1.5; paper 2.5)")
    scen.add_argument("--json", action="store_true", help="print one JSON object")
    scen.add_argument(
        "--profile", metavar="FILE", help="a stage profile: the controller is built on it"
    )
    scen.add_argument("--out", metavar="DIR", help="write telemetry.csv and figure.png here")
    scen.set_defaults(run=_scenario)

    b_ctl = bench_sub.add_parser("control", help="every controller figure, beside the paper's")
    b_ctl.add_argument("--json", action="store_true", help="print one JSON object")
    b_ctl.add_argument("--random-count", type=int, default=200, help="random moves (default 200)")
    b_ctl.add_argument(
        "--robust-count",
        type=int,
        default=50,
        help="random moves per robustness plant (default 50)",
    )
    b_ctl.set_defaults(run=_bench_control)

    b_lim = bench_sub.add_parser(
        "limit",
        help="the least time each move can take on the stage (a lower bound), beside the "
        "default controller's",
        description="The least time a move can take on the stage's model: the rough phase as "
        "a minimum-time problem on the 1 ms drive grid (drive voltage and amplifier current "
        "limits, coil inductance and resistance, back-EMF, damping, any friction between the "
        "Coulomb and the static; the table at rest within a PZT pulse's largest step of the "
        "target), plus the least time after one PZT pulse before the table is at rest. Printed "
        "per move beside the default controller's settle time on the stage, with the ratio.",
    )
    b_lim.add_argument("--json", action="store_true", help="print one JSON object")
    b_lim.add_argument("--plant", metavar="FILE", help="a plant file (default: the reference)")
    b_lim.add_argument(
        "--profile",
        metavar="FILE",
        help="a stage profile: the bound on its model, the controller built on it",
    )
    b_lim.add_argument("--random-count", type=int, default=200, help="random moves (default 200)")
    b_lim.add_argument("--seed", type=int, default=1, help="the random moves' seed (default 1)")
    b_lim.set_defaults(run=_bench_limit)

    b_jog = bench_sub.add_parser(
        "jog", help="continuous jogs: how straight at their speed, how far after a Stop"
    )
    b_jog.add_argument("--json", action="store_true", help="print one JSON object")
    b_jog.add_argument("--seeds", type=int, default=8, help="noise seeds per speed (default 8)")
    b_jog.set_defaults(run=_bench_jog)

    b_com = bench_sub.add_parser(
        "commission", help="commissioning on plants unlike the reference, before and after"
    )
    b_com.add_argument("--json", action="store_true", help="print one JSON object")
    b_com.add_argument("--count", type=int, default=50, help="random moves per plant (50)")
    b_com.add_argument("--seed", type=int, default=1, help="the moves' seed (default 1)")
    b_com.add_argument(
        "--plant",
        action="append",
        metavar="NAME",
        help="only this plant of the bench (repeatable; default: all nine)",
    )
    b_com.add_argument(
        "--family",
        type=int,
        metavar="N",
        help="N stages drawn at random (seeded by --seed) from labs' ranges instead of the "
        "nine plants: table 0.5-2 kg, 2.5-5 N/A, coil 2.5-6 ohm and 50-150 mH, friction 1-6 N "
        "(static 1.1-1.3 times), PZT stroke x0.3-2 and stiffness x0.2-2, breakaway 0.75-0.95, "
        "noise 0-2 nm; a stage whose coil cannot give 1.5 times its static friction is skipped",
    )
    b_com.set_defaults(run=_bench_commission)

    b_srv = bench_sub.add_parser("server", help="the console under many WebSocket clients")
    b_srv.add_argument("--json", action="store_true", help="print one JSON object")
    b_srv.add_argument("--clients", type=int, default=20, help="WebSocket clients (default 20)")
    b_srv.add_argument("--seconds", type=float, default=60.0, help="run length (default 60)")
    b_srv.add_argument(
        "--axes", type=int, default=1, help="simulated axes in one console (default 1)"
    )
    b_srv.add_argument(
        "--idle-seconds", type=float, default=10.0, help="CPU measured idle first (default 10)"
    )
    b_srv.set_defaults(run=_bench_server)

    b_con = bench_sub.add_parser("console", help="the browser console's plot rate and memory")
    b_con.add_argument("--json", action="store_true", help="print one JSON object")
    b_con.add_argument("--seconds", type=float, default=30.0, help="run length (default 30)")
    b_con.add_argument("--no-scene", action="store_true", help="serve without the 3D scene")
    b_con.set_defaults(run=_bench_console)

    b_dev = bench_sub.add_parser("device", help="the device link: round trips, 1 kHz lockstep")
    b_dev.add_argument("--json", action="store_true", help="print one JSON object")
    b_dev.add_argument("--seconds", type=float, default=60.0, help="lockstep run (default 60)")
    b_dev.add_argument(
        "--latency-seconds", type=float, default=5.0, help="per round-trip run (default 5)"
    )
    b_dev.set_defaults(run=_bench_device)

    b_rt = bench_sub.add_parser(
        "realtime", help="a board on its own clock, a busy host: faults, settle, horizon, stall"
    )
    b_rt.add_argument("--json", action="store_true", help="print one JSON object")
    b_rt.add_argument("--minutes", type=float, default=10.0, help="run length (default 10)")
    b_rt.add_argument("--clients", type=int, default=20, help="WebSocket clients (default 20)")
    b_rt.add_argument("--hogs", type=int, default=2, help="CPU hogs beside it (default 2)")
    b_rt.add_argument(
        "--lockstep-moves",
        type=int,
        default=None,
        help="moves of the lockstep run beside it (default: as many as the realtime run)",
    )
    b_rt.add_argument(
        "--axes", type=int, default=1, help="axes, each on an emulator of its own (default 1)"
    )
    b_rt.add_argument(
        "--horizon-ms",
        type=int,
        default=None,
        help="each board's command horizon, ms (default: the link's, 100 over TCP; 200 where "
        "the loop did not get real-time priority)",
    )
    b_rt.add_argument(
        "--url",
        help="drive this running console's first axis instead (the compose demo, say): the "
        "same moves, clients and hogs, no lockstep run and no stall",
    )
    b_rt.add_argument("--token", help="with --url: the console's token")
    b_rt.set_defaults(run=_bench_realtime)

    b_st = bench_sub.add_parser(
        "store", help="the recorder's store: bytes per hour, write rate, query times, retention"
    )
    b_st.add_argument("--json", action="store_true", help="print one JSON object")
    b_st.add_argument("--axes", type=int, default=3, help="axes writing at once (default 3)")
    b_st.add_argument(
        "--moves", type=int, default=100_000, help="finished moves in the index (default 100000)"
    )
    b_st.add_argument(
        "--telemetry-gb",
        type=float,
        default=1.0,
        help="GB of recorded telemetry generated for the queries and retention (default 1)",
    )
    b_st.set_defaults(run=_bench_store)

    b_soak = bench_sub.add_parser(
        "soak", help="a long run with the recorder on: memory, the store's consistency, SIGKILL"
    )
    b_soak.add_argument("--json", action="store_true", help="print one JSON object")
    b_soak.add_argument("--minutes", type=float, default=10.0, help="run length (default 10)")
    b_soak.add_argument("--clients", type=int, default=20, help="WebSocket clients (default 20)")
    b_soak.set_defaults(run=_bench_soak)

    b_ioc = bench_sub.add_parser(
        "ioc", help="the EPICS IOC beside REST: put to actuation and completion, .RBV rate, load"
    )
    b_ioc.add_argument("--json", action="store_true", help="print one JSON object")
    b_ioc.add_argument("--moves", type=int, default=20, help="moves each way (default 20)")
    b_ioc.add_argument(
        "--seconds",
        type=float,
        default=66.0,
        help="each load phase (default 66: the loop's lag covers its last 65 s)",
    )
    b_ioc.add_argument("--clients", type=int, default=20, help="CA monitor clients (default 20)")
    b_ioc.set_defaults(run=_bench_ioc)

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
    emu.set_defaults(run=_emulator)

    ioc = sub.add_parser(
        "ioc", help="an EPICS Channel Access server: one motor record per axis of a console"
    )
    ioc.add_argument("--prefix", required=True, help="PV prefix, e.g. LAB:PZ: (axis x: LAB:PZ:x)")
    ioc.add_argument(
        "--console", required=True, metavar="URL", help="the console, e.g. http://127.0.0.1:8000"
    )
    ioc.add_argument("--token", help="the console's API token (default: PIEZO_CONSOLE_TOKEN)")
    ioc.add_argument(
        "--interfaces",
        nargs="+",
        metavar="ADDR",
        help="addresses to serve on (default 127.0.0.1 only; 0.0.0.0 for every interface). "
        "Port and lists as EPICS has them: EPICS_CA_SERVER_PORT (default 5064), "
        "EPICS_CAS_BEACON_ADDR_LIST, EPICS_CAS_AUTO_BEACON_ADDR_LIST; clients set "
        "EPICS_CA_ADDR_LIST and EPICS_CA_AUTO_ADDR_LIST",
    )
    ioc.add_argument(
        "--read-only",
        action="store_true",
        help="refuse writes to the motion PVs (VAL, TWF, limits, ...); STOP and ESTOP still work",
    )
    ioc.set_defaults(run=_ioc)

    lat = sub.add_parser(
        "latency", help="how late this host wakes a 1 kHz loop; can it drive a realtime board"
    )
    lat.add_argument("--seconds", type=float, default=20.0, help="run length (default 20)")
    lat.add_argument("--json", action="store_true", help="print one JSON object")
    lat.set_defaults(run=_latency)

    ident = sub.add_parser("identify", help="identify the VCM parameters (paper Sec. VI.A)")
    ident.add_argument("--plant", metavar="FILE", help="plant parameter file (TOML)")
    ident.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    ident.add_argument("--json", action="store_true", help="print one JSON object")
    ident.set_defaults(run=_identify)

    com = sub.add_parser(
        "commission",
        help="measure a stage and write its profile (a simulated stage in simulated time, or "
        "an axis of a running console with --url)",
        description="Measure the stage (the VCM's identification on its bench, then rest, "
        "breakaway ramps, coil steps and PZT pulses on the stage, each fitted with its "
        "uncertainty), validate the measured model against the nominal one on random moves, "
        "and write the profile (TOML). Use it with `serve --profile FILE`, `profile = ` in "
        "console.toml, or `scenario ... --profile FILE`. With --url, an axis of a running "
        "console is commissioned in place (its stage: simulated, emulator or board; the VCM's "
        "bench identification is not made there): the console writes the profile in its data "
        "directory and builds the axis's controller on it if validation finds it no worse.",
    )
    com.add_argument(
        "--url", help="a running console, e.g. http://127.0.0.1:8000 (token: PIEZO_CONSOLE_TOKEN)"
    )
    com.add_argument("--axis", help="with --url: the axis (default: the console's first)")
    com.add_argument("--plant", metavar="FILE", help="plant parameter file (TOML) to simulate")
    com.add_argument(
        "--out",
        metavar="FILE",
        help="where to write the profile (default: the data directory's profiles/)",
    )
    com.add_argument("--data-dir", help="the data directory (as for serve)")
    com.add_argument("--force", action="store_true", help="replace --out if it exists")
    com.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    com.add_argument("--json", action="store_true", help="print one JSON object")
    com.set_defaults(run=_commission)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args))
    except _UsageError as exc:
        print(f"piezo-console: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("piezo-console: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
