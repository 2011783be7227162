"""The IOC with the real clients: a real console (two simulated axes), a real `piezo-console
ioc` process, caproto's repeater, and ophyd's EpicsMotor (caproto control layer), ophyd-async's
Motor (aioca) and Bluesky's RunEngine as a beamline runs them. Channel Access stays on
loopback, on ports of this module's own."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from backend.benchmarks.harness import Console, Ioc, Repeater, ca_env, free_ca_port
from tests.conftest import REPORTS

# caproto's client leaves a socket open when it checks for a running repeater (its own code,
# not ours): with warnings as errors that would fail the test that first connects.
pytestmark = [
    pytest.mark.filterwarnings("ignore::ResourceWarning"),
    pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning"),
]

MOVE_TIMEOUT_S = 60.0  # an ophyd move not done by then fails (a hung one would wait forever)
TOLERANCE_UM = 0.010 * (1 + 1e-6)  # the console's default tolerance (10 nm), one sensor step
PREFIX = "TST:"


@pytest.fixture(scope="module")
def ca(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """This module's CA environment, in this process (the clients) and the children, with a
    repeater that the fixture ends."""
    env = ca_env(free_ca_port())
    saved = dict(os.environ)
    os.environ.update({k: v for k, v in env.items() if k.startswith("EPICS_")})
    repeater = Repeater(env)
    yield env
    repeater.terminate()
    os.environ.clear()
    os.environ.update(saved)


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    folder = tmp_path_factory.mktemp("ioc-console")
    config = folder / "console.toml"
    config.write_text('[axes.x]\nstage = "sim"\n[axes.y]\nstage = "sim"\n', encoding="utf-8")
    server = Console(folder / "data", "--no-viser", "--config", str(config))
    yield server
    server.terminate()


@pytest.fixture(scope="module")
def ioc(ca: dict[str, str], console: Console) -> Iterator[Ioc]:
    process = Ioc(PREFIX, console.base_url, ca)
    yield process
    process.terminate()


@pytest.fixture(autouse=True)
def _logs_of_a_failure(request: pytest.FixtureRequest) -> Iterator[None]:
    """A failed test prints what the IOC and the console it ran against logged."""
    yield
    reports = request.node.stash.get(REPORTS, {})
    if not any(r.failed for r in reports.values()):
        return
    for name in ("ioc", "console"):
        process = request.node.funcargs.get(name)
        if process is None and name in request.fixturenames:
            process = request.getfixturevalue(name)
        if process is not None:
            print(f"--- {name} (pid {process.pid}) ---\n{''.join(process.stderr)[-20000:]}")


@pytest.fixture(scope="module")
def api(console: Console) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=f"{console.base_url}/api/v1", timeout=10.0) as client:
        yield client


@pytest.fixture(scope="module")
def ophyd_motors(ioc: Ioc) -> dict[str, Any]:
    from ophyd import set_cl

    set_cl("caproto")
    from ophyd import EpicsMotor

    motors = {
        a: EpicsMotor(f"{PREFIX}{a}", name=f"m{a}", timeout=MOVE_TIMEOUT_S) for a in ("x", "y")
    }
    for m in motors.values():
        m.wait_for_connection(timeout=20)
    return motors


@pytest.fixture(scope="module")
def run_engine() -> Any:
    from bluesky import RunEngine

    return RunEngine({})


class _Monitor:
    """The values a CA monitor of one PV delivers (caproto's threading client), in order."""

    def __init__(self, pv_name: str) -> None:
        from caproto.threading.client import Context

        self._context = Context()
        (pv,) = self._context.get_pvs(pv_name)
        pv.wait_for_connection(timeout=10)
        self.values: list[int] = []
        self._sub = pv.subscribe(data_type="time")
        self._sub.add_callback(self._update)  # held weakly by caproto: a bound method of ours
        deadline = time.monotonic() + 5.0
        while not self.values:
            assert time.monotonic() < deadline, f"no monitor update of {pv_name}"
            time.sleep(0.01)

    def _update(self, sub: Any, response: Any) -> None:
        self.values.append(int(response.data[0]))

    def close(self) -> list[int]:
        time.sleep(0.2)
        self._sub.clear()
        self._context.disconnect()
        return self.values


def _text(data: Any) -> str:
    """A string PV's value as caproto's client returns it (a list of bytes, or char codes)."""
    if len(data) and isinstance(data[0], bytes):
        return b"".join(data).decode().strip("\x00")
    return bytes(int(c) for c in data).decode().strip("\x00")


def _events(docs: list[tuple[str, dict[str, Any]]]) -> list[dict[str, Any]]:
    return [d["data"] for name, d in docs if name == "event"]


def _moves(api: httpx.Client, axis: str = "x") -> list[dict[str, Any]]:
    """Finished moves of the axis, oldest first (this module makes fewer than a page)."""
    moves = api.get(f"/axes/{axis}/moves", params={"limit": 1000})
    assert moves.status_code == 200, moves.text
    return list(moves.json())


def _move_count(api: httpx.Client, axis: str = "x") -> int:
    """How many moves the console has recorded, once its index has caught up (it writes a
    finished move shortly after the move ends)."""
    count = len(_moves(api, axis))
    while True:
        time.sleep(0.3)
        again = len(_moves(api, axis))
        if again == count:
            return count
        count = again


def _position(api: httpx.Client, axis: str = "x") -> float:
    return float(api.get(f"/axes/{axis}/state").json()["position_um"])


def _still(api: httpx.Client, axis: str = "x") -> float:
    """The position 0.2 s after now (a caller compares it with one before)."""
    time.sleep(0.2)
    return _position(api, axis)


def _at_rest(api: httpx.Client, axis: str = "x") -> None:
    """Reset through the IOC (which holds the lease) until the axis rests, as an operator
    would: a reset refused while a replaced loop is starting again is asked again. (A reset
    sent then waited 2 s for the loop and the CA write timed out: a chance failure with two
    CPU hogs.)"""
    from caproto import CaprotoTimeoutError, ErrorResponseReceived
    from caproto.sync.client import write

    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        state = api.get(f"/axes/{axis}/state").json()
        if state["mode"] in ("idle", "holding"):
            return
        back = api.get(f"/axes/{axis}/diagnostics").json()["loop_alive"]
        if state["mode"] in ("fault", "estop") and back:
            with contextlib.suppress(ErrorResponseReceived, CaprotoTimeoutError):
                write(f"{PREFIX}RESET", 1, notify=True, repeater=False, timeout=5.0)
        time.sleep(0.05)
    raise AssertionError(f"axis {axis} not at rest: {state}")


def test_ophyd_epicsmotor_scans_5_points_10_nm_apart(
    ophyd_motors: dict[str, Any], run_engine: Any, api: httpx.Client
) -> None:
    import bluesky.plans as bp
    from ophyd.sim import det

    m = ophyd_motors["x"]
    assert m.egu == "um" and m.precision == 3
    assert m.limits == (-5.0, 485.0)
    dmov = _Monitor(f"{PREFIX}x.DMOV")
    docs: list[tuple[str, dict[str, Any]]] = []
    run_engine(bp.scan([det], m, 100.0, 100.04, 5), lambda n, d: docs.append((n, d)))
    events = _events(docs)
    targets = [100.0 + 0.01 * i for i in range(5)]
    readbacks = [e["mx"] for e in events]
    assert len(events) == 5, docs
    for target, readback in zip(targets, readbacks, strict=True):
        assert abs(readback - target) <= TOLERANCE_UM, (targets, readbacks)
        assert abs(_position(api) - readbacks[-1]) <= TOLERANCE_UM
    # DMOV 1 -> 0 -> 1 exactly once per move: 5 moves, 5 falls and 5 rises (an update
    # that repeats the value, as an alarm change sends, is no transition)
    values = dmov.close()
    transitions = [v for i, v in enumerate(values) if i and v != values[i - 1]]
    assert transitions == [0, 1] * 5, values
    print("ophyd EpicsMotor scan readbacks (um):", readbacks)


def test_ophyd_async_motor_moves_and_scans(ioc: Ioc, run_engine: Any, api: httpx.Client) -> None:
    import bluesky.plan_stubs as bps
    import bluesky.plans as bp
    from ophyd.sim import det
    from ophyd_async.core import init_devices
    from ophyd_async.epics.motor import Motor

    with init_devices():
        m = Motor(f"ca://{PREFIX}x", name="ax")
    run_engine(bps.mv(m, 250.0))
    assert abs(_position(api) - 250.0) <= TOLERANCE_UM
    docs: list[tuple[str, dict[str, Any]]] = []
    run_engine(bp.scan([det], m, 250.0, 250.04, 5), lambda n, d: docs.append((n, d)))
    readbacks = [e["ax"] for e in _events(docs)]
    assert len(readbacks) == 5
    for i, readback in enumerate(readbacks):
        assert abs(readback - (250.0 + 0.01 * i)) <= TOLERANCE_UM, readbacks
    print("ophyd-async Motor scan readbacks (um):", readbacks)


def test_a_target_outside_the_limits_raises_the_clients_limit_error_and_nothing_moves(
    ophyd_motors: dict[str, Any], ioc: Ioc, run_engine: Any, api: httpx.Client
) -> None:
    import bluesky.plan_stubs as bps
    from ophyd.utils import LimitError
    from ophyd_async.core import init_devices
    from ophyd_async.epics.motor import Motor, MotorLimitsError

    _at_rest(api)
    before, moves = _position(api), _move_count(api)
    with pytest.raises(LimitError):
        ophyd_motors["x"].set(600.0)
    with init_devices():
        m = Motor(f"ca://{PREFIX}x", name="lim")
    with pytest.raises(Exception) as raised:  # the RunEngine re-raises the plan's error
        run_engine(bps.mv(m, -20.0))
    assert isinstance(raised.value, MotorLimitsError) or "limits" in str(raised.value)
    assert _move_count(api) == moves, "a move was started"
    assert abs(_position(api) - before) <= TOLERANCE_UM


def test_stop_mid_move_stops_it_and_the_client_reports_it(
    ophyd_motors: dict[str, Any], console: Console, api: httpx.Client
) -> None:
    """A STOP while the table is on its way: the move ends stopped short of its target, the
    put fails with an alarm, and DMOV toggles once. (A move is 0.2 s, and caproto's own write
    searches for the PV first: with two CPU hogs beside the suite one STOP came after the move
    had settled, and the put succeeded. Such a trial, the console's record saying "settled",
    is made again, never judged.)"""
    from caproto.sync.client import write

    m = ophyd_motors["x"]
    for _ in range(5):
        _at_rest(api)
        target = 470.0 if _position(api) < 240.0 else 10.0
        dmov = _Monitor(f"{PREFIX}x.DMOV")
        moves_seen = sum(1 for e in console.audit() if e["command"] == "move")
        status = m.set(target)
        deadline = time.monotonic() + 5.0
        # The console took the move (its audit says so), and the table is on its way: the
        # whole move, rough and precision, not only its first tenth of a second in rough.
        while sum(1 for e in console.audit() if e["command"] == "move") == moves_seen:
            assert time.monotonic() < deadline, "the console never got the move"
            time.sleep(0.002)
        while api.get("/axes/x/state").json()["mode"] not in ("rough", "precision"):
            assert time.monotonic() < deadline, "the move did not start"
            time.sleep(0.002)
        write(f"{PREFIX}x.STOP", 1, notify=True, repeater=False)
        failure = None
        try:
            status.wait(10)
        except Exception as exc:  # what a plan sees: the move failed, with the alarm
            failure = exc
        _move_count(api)  # the index has caught up
        last = _moves(api)[-1]
        if failure is None and last["status"] == "settled":
            dmov.close()
            continue  # the STOP came after the move had ended: no trial
        break
    else:
        raise AssertionError("in 5 trials the STOP never reached the console mid-move")
    assert failure is not None and re.search(r"(?i)fail|alarm", str(failure)), failure
    assert not status.success
    assert last["status"] == "stopped", last
    assert abs(_position(api) - target) > 1.0, "it ran on to its target"
    assert m.user_readback.alarm_severity > 0  # the stop shows on .RBV
    _at_rest(api)
    values = dmov.close()
    transitions = [v for i, v in enumerate(values) if i and v != values[i - 1]]
    assert transitions == [0, 1], values  # one motion, braking included


def test_a_stop_right_after_a_put_ends_that_move_though_the_loop_reads_both_in_one_tick(
    ophyd_motors: dict[str, Any], console: Console, api: httpx.Client
) -> None:
    """An EPICS client's STOP 0.1 ms after its VAL put (the console's loop held meanwhile, so
    that it reads both the move and the Stop at its next tick): the move ends stopped, the put
    fails with an alarm, and the table stays where it was. (A trial the loop's watchdog cut
    short, the hold being too long for it, is made again, never judged.)"""
    from caproto.sync.client import write

    m = ophyd_motors["x"]
    for _ in range(5):
        _at_rest(api)
        before = _position(api)
        diag = api.get("/axes/x/diagnostics").json()
        pid, restarts = int(diag["loop_pid"]), diag["loop_restarts"]
        moves_seen = sum(1 for e in console.audit() if e["command"] == "move")
        os.kill(pid, signal.SIGSTOP)
        try:
            status = m.set(470.0 if before < 240.0 else 10.0)
            deadline = time.monotonic() + 5.0
            while sum(1 for e in console.audit() if e["command"] == "move") == moves_seen:
                assert time.monotonic() < deadline, "the console never got the move"
                time.sleep(0.001)
            write(f"{PREFIX}x.STOP", 1, notify=True, repeater=False)
        finally:
            # The watchdog may have replaced the held loop already (then the trial is again).
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        with pytest.raises(Exception, match=r"(?i)fail|alarm"):
            status.wait(10)
        if api.get("/axes/x/diagnostics").json()["loop_restarts"] == restarts:
            break
    else:
        raise AssertionError("the loop was replaced in every trial")
    _move_count(api)  # the index has caught up
    last = _moves(api)[-1]
    assert last["status"] == "stopped", last
    assert abs(_position(api) - before) < 0.5, "the move ran after the stop"
    assert m.user_readback.alarm_severity > 0  # the stop shows on .RBV
    _at_rest(api)


def test_a_fault_mid_move_fails_the_plan_with_an_alarm(
    ophyd_motors: dict[str, Any], run_engine: Any, api: httpx.Client
) -> None:
    import bluesky.plan_stubs as bps
    from bluesky.utils import FailedStatus

    m = ophyd_motors["x"]
    _at_rest(api)
    target = 470.0 if _position(api) < 240.0 else 10.0

    def fault_soon() -> None:
        # Moving (rough or precision): with two CPU hogs a poll missed the 0.1 s of rough.
        deadline = time.monotonic() + 5.0
        while api.get("/axes/x/state").json()["mode"] not in ("rough", "precision"):
            assert time.monotonic() < deadline
            time.sleep(0.005)
        assert api.post("/sim/faults", json={"fault": "amplifier_overload"}).status_code == 202

    import threading

    thread = threading.Thread(target=fault_soon)
    thread.start()
    try:
        with pytest.raises(FailedStatus):
            run_engine(bps.mv(m, target))
    finally:
        thread.join()
        api.delete("/sim/faults")
    from caproto.sync.client import read

    rbv = read(f"{PREFIX}x.RBV", data_type="time", repeater=False)
    assert int(rbv.metadata.severity) == 2, rbv.metadata  # MAJOR
    assert "amplifier" in _text(read(f"{PREFIX}x:FAULT", repeater=False).data)
    _at_rest(api)  # reset through {PREFIX}RESET


def test_a_move_the_console_refuses_fails_the_clients_move_at_once(
    ophyd_motors: dict[str, Any], run_engine: Any, api: httpx.Client
) -> None:
    """E-stopped, the console refuses a move. The record still toggles .DMOV (with .RBV in a
    MAJOR alarm), as a motor record does for a move it cannot make: EpicsMotor puts VAL
    without waiting and ends its move on DMOV's 0 -> 1, so a put refused with DMOV left at 1
    hung its plan for good."""
    import bluesky.plan_stubs as bps
    from bluesky.utils import FailedStatus
    from caproto.sync.client import read, write

    _at_rest(api)
    moves = _move_count(api)
    write(f"{PREFIX}ESTOP", 1, notify=True, repeater=False)
    try:
        # The drives at zero, a table that was holding springs back its presliding (1.3 um
        # once): where it comes to rest is where nothing may move it from.
        before, deadline = _position(api), time.monotonic() + 5.0
        while abs((now := _still(api)) - before) > TOLERANCE_UM:
            assert time.monotonic() < deadline, f"still moving e-stopped: {before} -> {now} um"
            before = now
        started = time.monotonic()
        with pytest.raises(FailedStatus):
            run_engine(bps.mv(ophyd_motors["x"], before + (20.0 if before < 240.0 else -20.0)))
        assert time.monotonic() - started < 10.0
        rbv = read(f"{PREFIX}x.RBV", data_type="time", repeater=False)
        assert int(rbv.metadata.severity) == 2, rbv.metadata  # MAJOR
        assert int(read(f"{PREFIX}x.DMOV", repeater=False).data[0]) == 1
        assert _move_count(api) == moves, "a move was started"
        assert abs(_position(api) - before) <= TOLERANCE_UM
    finally:
        _at_rest(api)  # through {PREFIX}RESET


def test_two_axes_in_a_grid_scan(
    ophyd_motors: dict[str, Any], run_engine: Any, api: httpx.Client
) -> None:
    import bluesky.plans as bp
    from ophyd.sim import det

    _at_rest(api, "x")
    _at_rest(api, "y")
    mx, my = ophyd_motors["x"], ophyd_motors["y"]
    docs: list[tuple[str, dict[str, Any]]] = []
    plan = bp.grid_scan([det], mx, 50.0, 52.0, 3, my, 20.0, 21.0, 3, snake_axes=False)
    run_engine(plan, lambda n, d: docs.append((n, d)))
    events = _events(docs)
    assert len(events) == 9
    grid = [(50.0 + i, 20.0 + 0.5 * j) for i in range(3) for j in range(3)]
    for (tx, ty), e in zip(grid, events, strict=True):
        assert abs(e["mx"] - tx) <= TOLERANCE_UM and abs(e["my"] - ty) <= TOLERANCE_UM, e


def test_extra_pvs_and_the_record_fields_a_client_reads(ioc: Ioc, api: httpx.Client) -> None:
    from caproto.sync.client import read, write

    _at_rest(api)
    # :MODE follows the console's state by a poll (after a stop, "stopping" for a moment)
    deadline = time.monotonic() + 2.0
    while (mode := _text(read(f"{PREFIX}x:MODE", repeater=False).data)) not in ("idle", "holding"):
        assert time.monotonic() < deadline, mode
        time.sleep(0.05)
    assert _text(read(f"{PREFIX}x:FAULT", repeater=False).data) == ""
    for field, value in (("MRES", 0.00001), ("PREC", 3), ("RDBD", 0.01), ("DHLM", 485.0)):
        assert read(f"{PREFIX}x.{field}", repeater=False).data[0] == pytest.approx(value), field
    assert _text(read(f"{PREFIX}x.EGU", repeater=False).data) == "um"
    msta = int(read(f"{PREFIX}x.MSTA", repeater=False).data[0])
    assert msta & (1 << 1) and not msta & (1 << 10)  # done, not moving
    # HLM is the console's soft limit, and the control limit of VAL
    write(f"{PREFIX}x.HLM", 400.0, notify=True, repeater=False)
    assert api.get("/axes/x/config").json()["soft_max_um"] == 400.0
    assert read(f"{PREFIX}x.DHLM", repeater=False).data[0] == 400.0
    assert (
        read(f"{PREFIX}x.VAL", data_type="control", repeater=False).metadata.upper_ctrl_limit
        == 400.0
    )
    with pytest.raises(Exception, match=r"(?i)fail|limit"):
        write(f"{PREFIX}x.VAL", 450.0, notify=True, timeout=5, repeater=False)
    write(f"{PREFIX}x.HLM", 485.0, notify=True, repeater=False)
    assert api.get("/axes/x/config").json()["soft_max_um"] == 485.0
    # tweak: TWF moves by TWV, the put completing when it has settled
    start = float(read(f"{PREFIX}x.VAL", repeater=False).data[0])
    write(f"{PREFIX}x.TWV", 0.5, notify=True, repeater=False)
    write(f"{PREFIX}x.TWF", 1, notify=True, timeout=10, repeater=False)
    assert abs(_position(api) - (start + 0.5)) <= TOLERANCE_UM
    # a new VAL mid-move supersedes the old one: the first put completes with the second move
    with contextlib.suppress(Exception):
        write(f"{PREFIX}x.VAL", 300.0, notify=False, repeater=False)
    time.sleep(0.05)
    write(f"{PREFIX}x.VAL", 120.0, notify=True, timeout=10, repeater=False)
    assert abs(_position(api) - 120.0) <= TOLERANCE_UM
    assert abs(float(read(f"{PREFIX}x.RBV", repeater=False).data[0]) - 120.0) <= TOLERANCE_UM


def test_a_read_only_ioc_refuses_motion_but_stop_still_works(
    ca: dict[str, str], console: Console, api: httpx.Client, ioc: Ioc
) -> None:
    from caproto.sync.client import read, write

    port = free_ca_port()
    env = dict(ca, EPICS_CA_SERVER_PORT=str(port), EPICS_CAS_SERVER_PORT=str(port))
    watcher = Ioc("RO:", console.base_url, env, "--read-only")
    saved = os.environ["EPICS_CA_SERVER_PORT"]
    try:
        os.environ["EPICS_CA_SERVER_PORT"] = str(port)
        _at_rest(api)
        before, moves = _position(api), _move_count(api)
        with pytest.raises(Exception, match=r"(?i)write|access|fail"):
            write("RO:x.VAL", before + 5.0, notify=True, timeout=5, repeater=False)
        assert _move_count(api) == moves
        assert abs(float(read("RO:x.RBV", repeater=False).data[0]) - before) <= TOLERANCE_UM
        write("RO:x.STOP", 1, notify=True, timeout=5, repeater=False)  # allowed
    finally:
        os.environ["EPICS_CA_SERVER_PORT"] = saved
        watcher.terminate()


def test_a_lost_console_makes_the_records_read_invalid(ca: dict[str, str], tmp_path: Path) -> None:
    from caproto.sync.client import read

    port = free_ca_port()
    env = dict(ca, EPICS_CA_SERVER_PORT=str(port), EPICS_CAS_SERVER_PORT=str(port))
    server = Console(tmp_path / "data", "--no-viser")
    watcher = Ioc("LOST:", server.base_url, env)
    saved = os.environ["EPICS_CA_SERVER_PORT"]
    try:
        os.environ["EPICS_CA_SERVER_PORT"] = str(port)
        assert int(read("LOST:x.RBV", data_type="time", repeater=False).metadata.severity) == 0
        server.terminate()
        deadline = time.monotonic() + 5.0
        while int(read("LOST:x.RBV", data_type="time", repeater=False).metadata.severity) != 3:
            assert time.monotonic() < deadline, f"not INVALID: {watcher.log()}"
            time.sleep(0.1)
        msta = int(read("LOST:x.MSTA", repeater=False).data[0])
        assert msta & (1 << 12) and msta & (1 << 9)  # comm error, problem
    finally:
        os.environ["EPICS_CA_SERVER_PORT"] = saved
        watcher.terminate()
        server.terminate()


def test_the_bluesky_example_scans_and_plots(ioc: Ioc, ca: dict[str, str], tmp_path: Path) -> None:
    import subprocess
    import sys

    from backend.benchmarks.harness import REPO

    png = tmp_path / "scan.png"
    done = subprocess.run(
        [sys.executable, str(REPO / "examples" / "bluesky_scan.py"), PREFIX, str(png)],
        env=dict(ca, MPLBACKEND="Agg"),
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert "in 5 points" in done.stdout
    assert png.stat().st_size > 5000


def test_set_redefines_the_user_position_through_off_and_estop_stops_every_axis(
    ioc: Ioc, api: httpx.Client
) -> None:
    from caproto.sync.client import read, write

    _at_rest(api)
    dial = _position(api)
    # SET Set + FOFF Variable: a VAL put redefines the user position (OFF), nothing moves
    write(f"{PREFIX}x.SET", 1, notify=True, repeater=False)
    time.sleep(0.3)  # the IOC polls the console's limits meanwhile: they must stay lifted
    write(f"{PREFIX}x.VAL", dial + 1000.0, notify=True, repeater=False)
    write(f"{PREFIX}x.SET", 0, notify=True, repeater=False)
    # OFF = VAL - the reading at the put, which may be a count (10 nm) from `dial`: noise is on
    offset = read(f"{PREFIX}x.OFF", repeater=False).data[0]
    assert offset == pytest.approx(1000.0, abs=0.011)
    assert abs(_position(api) - dial) <= TOLERANCE_UM  # the stage did not move
    deadline = time.monotonic() + 2.0
    while abs(read(f"{PREFIX}x.RBV", repeater=False).data[0] - (dial + 1000.0)) > 0.011:
        assert time.monotonic() < deadline, "RBV is not in user units"
        time.sleep(0.05)
    assert read(f"{PREFIX}x.HLM", repeater=False).data[0] == pytest.approx(485.0 + offset)
    # a user target moves the stage to user - OFF
    write(f"{PREFIX}x.VAL", 1200.0, notify=True, timeout=10, repeater=False)
    assert abs(_position(api) - 200.0) <= TOLERANCE_UM
    # FOFF Frozen: SET is refused, OFF unchanged
    write(f"{PREFIX}x.FOFF", 1, notify=True, repeater=False)
    write(f"{PREFIX}x.SET", 1, notify=True, repeater=False)
    with pytest.raises(Exception, match=r"(?i)fail|frozen"):
        write(f"{PREFIX}x.VAL", 5.0, notify=True, repeater=False)
    write(f"{PREFIX}x.SET", 0, notify=True, repeater=False)
    write(f"{PREFIX}x.FOFF", 0, notify=True, repeater=False)
    write(f"{PREFIX}x.OFF", 0.0, notify=True, repeater=False)
    assert read(f"{PREFIX}x.HLM", repeater=False).data[0] == pytest.approx(485.0)
    # ESTOP: every axis e-stopped, drives at zero; RESET clears it
    write(f"{PREFIX}ESTOP", 1, notify=True, repeater=False)
    for axis in ("x", "y"):
        state = api.get(f"/axes/{axis}/state").json()
        assert state["mode"] == "estop" and state["vcm_voltage_v"] == 0, state
    _at_rest(api, "x")  # through {PREFIX}RESET
    _at_rest(api, "y")
