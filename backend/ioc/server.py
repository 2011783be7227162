"""`piezo-console ioc`: a Channel Access server with one motor record per axis of a console.

It is a client of the console's API like any other (so it may run on another machine): it reads
the axes from GET /axes, follows the telemetry WebSocket for the readback, polls each axis's
state and configuration, and moves through the API, taking the control lease on its first move
(another client holding it is told to the CA client as the put's failure). Served:

    {prefix}{axis}          the motor record (EGU um, PREC 3, MRES 0.00001)
    {prefix}{axis}:MODE     the axis's mode (string)
    {prefix}{axis}:ERROR_NM target minus position (nm)
    {prefix}{axis}:FAULT    the fault's cause ('' when none)
    {prefix}{axis}:PULSES   PZT pulses fired
    {prefix}ESTOP           put 1: e-stop every axis (allowed even with --read-only)
    {prefix}RESET           put 1: clear a fault or an e-stop on every axis

A console that stops answering puts every PV in INVALID alarm (COMM); it clears when the
console answers again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import time
from typing import Any

from caproto import AccessRights, AlarmSeverity, AlarmStatus
from caproto.asyncio.server import Context
from caproto.server import PVGroup, pvproperty

from backend.client import AsyncConsoleClient, ConsoleError
from backend.ioc.record import AxisRecord, MoveRefused

log = logging.getLogger("piezo-console.ioc")

POLL_STATE_S = 0.1  # each axis's state and configuration
LOST_AFTER_FAILURES = 3  # polls in a row without an answer: the console is lost
# Motion PVs a read-only IOC refuses (STOP and ESTOP stay writable: stop always wins).
MOTION_FIELDS = (
    "VAL", "DVAL", "RVAL", "RLV", "TWF", "TWR", "TWV", "SPMG", "HLM", "LLM", "DHLM", "DLLM",
    "RDBD", "OFF", "SET", "FOFF", "DIR", "HOMF", "HOMR", "VELO", "ACCL",
)  # fmt: skip


class ConsoleLink:
    """What every record shares: the console's client, its reachability, the options."""

    def __init__(self, url: str, token: str | None, prefix: str, read_only: bool) -> None:
        self.url, self.prefix, self.read_only = url, prefix, read_only
        client_id = f"ioc@{socket.gethostname()}"[:64]
        self.client = AsyncConsoleClient(url, token, client_id=client_id, timeout_s=5.0)
        self.lost = False
        self.failures = 0
        self.axes: dict[str, AxisRecord] = {}


class ConsolePVs(PVGroup):
    """The PVs of the whole console: ESTOP and RESET."""

    estop = pvproperty(value=0, name="ESTOP", doc="put 1: both drives to zero on every axis")
    reset = pvproperty(value=0, name="RESET", doc="put 1: clear a fault or e-stop on every axis")

    link: ConsoleLink

    @estop.putter  # type: ignore[no-redef]
    async def estop(self, instance: Any, value: int) -> int:
        if value:
            await self.link.client.estop()
        return 0

    @reset.putter  # type: ignore[no-redef]
    async def reset(self, instance: Any, value: int) -> int:
        if value:
            if self.link.read_only:
                raise MoveRefused("this IOC is read-only (--read-only)")
            await self.link.client.reset()
        return 0


def _read_only(pv: Any) -> None:
    """Clients see the PV as read-only (caget -a shows it; a put is refused by the server)."""
    pv.check_access = lambda hostname, username: AccessRights.READ


async def build(link: ConsoleLink) -> dict[str, Any]:
    """The records of every axis the console has, in its order; returns the PV database."""
    infos = await link.client.axes()
    pvdb: dict[str, Any] = {}
    top = ConsolePVs(prefix=link.prefix)
    top.link = link
    pvdb.update(top.pvdb)
    for info in infos:
        name = info["name"]
        record = AxisRecord(prefix=f"{link.prefix}{name}")
        record.setup(link, name)
        link.axes[name] = record
        await record.init_fields(info)
        record.lost = False
        pvdb.update(record.pvdb)
        if link.read_only:
            _read_only(record.motor)
            for field in MOTION_FIELDS:  # the record's fields, by their names
                if field in record.f.pvdb:
                    _read_only(record.f.pvdb[field])
    if link.read_only:
        _read_only(top.reset)
    return pvdb


async def _set_lost(link: ConsoleLink, lost: bool, why: str = "") -> None:
    if lost == link.lost:
        return
    link.lost = lost
    if lost:
        log.error("the console at %s is lost: %s", link.url, why)
    else:
        log.warning("the console at %s answers again", link.url)
    status = AlarmStatus.COMM if lost else AlarmStatus.NO_ALARM
    severity = AlarmSeverity.INVALID_ALARM if lost else AlarmSeverity.NO_ALARM
    for record in link.axes.values():
        if lost:
            await record.finish(f"the console was lost: {why}", AlarmSeverity.INVALID_ALARM)
        pvs = [*record.pvdb.values(), *record.f.pvdb.values()]  # the record's fields too
        alarms = {id(pv.alarm): pv.alarm for pv in pvs}
        for alarm in alarms.values():
            await alarm.write(status=status, severity=severity)
        await record.update_status()


async def poll_state(link: ConsoleLink) -> None:
    """Each axis's mode, fault, error, pulses and configuration, every POLL_STATE_S."""
    while True:
        try:
            await _poll_once(link)
        except Exception:  # a defect: said, and the polling goes on
            log.exception("polling the console failed")
        await asyncio.sleep(POLL_STATE_S)


async def _poll_once(link: ConsoleLink) -> None:
    asked_at = time.monotonic()
    try:
        infos = await link.client.axes()
    except ConsoleError as exc:
        link.failures += 1
        if link.failures >= LOST_AFTER_FAILURES:
            await _set_lost(link, True, str(exc))
        return
    link.failures = 0
    await _set_lost(link, False)
    for info in infos:
        record = link.axes.get(info["name"])
        if record is not None:
            await record.apply_config(info["config"], asked_at)
            await record.apply_state(info["state"], asked_at)


async def follow_telemetry(link: ConsoleLink) -> None:
    """The readback of every axis from the telemetry WebSocket (reconnects when it drops)."""
    while True:
        try:
            async for sample in link.client.telemetry(open_timeout_s=5.0):
                record = link.axes.get(sample.get("axis", ""))
                if record is not None:
                    await record.sample(
                        sample.get("position_um"), sample.get("t_s"), sample.get("mode", "")
                    )
        except (TimeoutError, OSError, ConsoleError) as exc:
            log.debug("telemetry: %s", exc)
        except Exception as exc:  # websockets' ConnectionClosed and kin: connect again
            log.debug("telemetry closed: %s", exc)
        await asyncio.sleep(0.2)


class _OneLine(logging.Filter):
    """caproto logs a refused write with its traceback; an operator needs the one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            record.msg, record.args, record.exc_info = "write refused: %s", (exc,), None
            record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


def _logging() -> None:
    logging.basicConfig(level=logging.WARNING, format="piezo-console ioc: %(message)s")
    for name in ("caproto.circ", "caproto.ctx"):
        logging.getLogger(name).addFilter(_OneLine())


def loopback_defaults(interfaces: list[str]) -> None:
    """Served on loopback only, the beacons and name searches stay there too, unless the lab
    has set its own EPICS_CAS_* / EPICS_CA_* variables."""
    if all(i.startswith("127.") or i == "localhost" for i in interfaces):
        os.environ.setdefault("EPICS_CAS_BEACON_ADDR_LIST", "127.255.255.255")
        os.environ.setdefault("EPICS_CAS_AUTO_BEACON_ADDR_LIST", "NO")


async def serve(
    url: str,
    prefix: str,
    token: str | None = None,
    interfaces: list[str] | None = None,
    read_only: bool = False,
    ready: asyncio.Event | None = None,
) -> None:
    interfaces = interfaces or ["127.0.0.1"]
    _logging()
    loopback_defaults(interfaces)
    link = ConsoleLink(url, token, prefix, read_only)
    pvdb = await build(link)
    ctx = Context(pvdb, interfaces)
    names = ", ".join(f"{prefix}{a}" for a in link.axes)
    env = os.environ
    port = env.get("EPICS_CA_SERVER_PORT") or 5064  # caproto serves on this one
    print(
        f"piezo-console ioc: serving {names} (+ :MODE :ERROR_NM :FAULT :PULSES, {prefix}ESTOP, "
        f"{prefix}RESET) on {', '.join(interfaces)} port {port}"
        f", for the console at {url}{' (read-only)' if read_only else ''}",
        flush=True,
    )
    tasks = [
        asyncio.create_task(poll_state(link)),
        asyncio.create_task(follow_telemetry(link)),
    ]
    if ready is not None:
        ready.set()
    try:
        await ctx.run()
    finally:
        for task in tasks:
            task.cancel()
        with contextlib.suppress(Exception):
            await link.client.aclose()
