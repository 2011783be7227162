"""The stage emulator: a Board (backend.hardware.board, the simulator behind the wire
protocol) served in a process of its own over real TCP sockets and, with a pseudo-terminal pair,
a real serial line: `piezo-console emulator`. It stands in for the real board; in realtime it
keeps its own clock.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import time
import tty

from backend.hardware import protocol as pr
from backend.hardware import rtsched
from backend.hardware.board import Board
from backend.hardware.protocol import Fault, MsgType
from sim import StageParams


class _Peer:
    """One connection (a TCP client or the pty master): its decoder and its last reply."""

    def __init__(self, fd: int, sock: socket.socket | None) -> None:
        self.fd = fd
        self.sock = sock
        self.decoder = pr.StreamDecoder()
        self.last: tuple[int, int, bytes] | None = None  # (type, seq, reply) for repeats
        self.gone = False  # the console closed or reset the connection under a reply

    def send(self, data: bytes) -> None:
        try:
            if self.sock is not None:
                self.sock.sendall(data)
            else:
                os.write(self.fd, data)
        except BlockingIOError:
            pass  # nobody reads the serial line: the frame is lost, as on a wire
        except OSError:
            self.gone = self.sock is not None  # reset or broken: that connection only ends


class EmulatorServer:
    """Serves a Board over TCP (every connected client) and optionally a pty (serial line)."""

    def __init__(
        self, board: Board, host: str = "127.0.0.1", port: int = 0, serial: bool = False
    ) -> None:
        self.board = board
        self.listener = socket.create_server((host, port))
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.url = f"tcp://{host}:{self.port}"
        self.serial_path: str | None = None
        self._peers: dict[int, _Peer] = {}
        self._pending: list[tuple[float, _Peer, bytes]] = []  # delayed replies
        self._slave_fd: int | None = None
        if serial:
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._slave_fd = slave  # held open so the line survives the console reopening it
            self.serial_path = os.ttyname(slave)
            self._peers[master] = _Peer(master, None)
        self.running = True

    def serve_forever(self) -> None:
        board = self.board
        try:
            while self.running:
                now = time.monotonic()
                board.poll(now)
                if board.horizon_trip is not None:
                    tick, came, end = board.horizon_trip
                    board.horizon_trip = None
                    print(
                        f"piezo-console emulator: horizon ran out at tick {tick}: drives at zero "
                        f"{tick - came} ms after the last plan came (it planned up to tick "
                        f"{end - 1})",
                        flush=True,
                    )
                deadline = board.next_deadline(now)
                if self._pending:
                    deadline = min(deadline, *(p[0] for p in self._pending))
                fds = [self.listener.fileno(), *self._peers]
                ready, _, _ = select.select(fds, [], [], max(0.0, deadline - time.monotonic()))
                for fd in ready:
                    if fd == self.listener.fileno():
                        self._accept()
                    elif fd in self._peers:
                        self._receive(self._peers[fd])
                self._flush_pending(time.monotonic())
                for peer in [p for p in self._peers.values() if p.gone]:
                    self._drop_peer(peer)
        finally:
            self.close()

    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except BlockingIOError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._peers[sock.fileno()] = _Peer(sock.fileno(), sock)

    def _drop_peer(self, peer: _Peer) -> None:
        del self._peers[peer.fd]
        self._pending = [p for p in self._pending if p[1] is not peer]
        if peer.sock is not None:
            peer.sock.close()

    def _receive(self, peer: _Peer) -> None:
        try:
            data = peer.sock.recv(65536) if peer.sock is not None else os.read(peer.fd, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            if peer.sock is not None:
                self._drop_peer(peer)
            return
        peer.decoder.feed(data)
        board = self.board
        while not peer.gone:
            try:
                frame = peer.decoder.next()
            except pr.ProtocolError as exc:
                board.counters.bad_frames += 1
                if exc.kind == "version" and exc.version is not None:
                    # Say so, in this side's version: a console of another version learns why.
                    board.counters.version_refused += 1
                    message = pr.version_message(exc.version).encode()
                    peer.send(
                        pr.encode(MsgType.ERROR | pr.REPLY, peer.decoder.last_bad_seq or 0, message)
                    )
                continue
            if frame is None:
                return
            self._answer(peer, frame)

    def _answer(self, peer: _Peer, frame: pr.Frame) -> None:
        board = self.board
        now = time.monotonic()
        if peer.last is not None and peer.last[:2] == (frame.msg_type, frame.seq):
            board.counters.repeats += 1  # a resend: the same reply, no second step
            reply = peer.last[2]
            if frame.msg_type in (MsgType.EXCHANGE, MsgType.HEARTBEAT):
                board._heard_wall = now
        else:
            reply = board.handle(frame, now)
            peer.last = (frame.msg_type, frame.seq, reply)
        if frame.msg_type != MsgType.CONTROL:  # control always gets through, to clear faults
            if board.link_fault(Fault.DROP_FRAMES):
                board.counters.dropped += 1
                return
            if board.link_fault(Fault.CORRUPT_FRAMES):
                board.counters.corrupted += 1
                damaged = bytearray(reply)
                damaged[pr.HEADER_SIZE] ^= 0xFF
                reply = bytes(damaged)
        delay = board.reply_delay_s() if frame.msg_type != MsgType.CONTROL else 0.0
        if delay > 0.0:
            self._pending.append((now + delay, peer, reply))
        else:
            peer.send(reply)

    def _flush_pending(self, now: float) -> None:
        if not self._pending:
            return
        due = [p for p in self._pending if p[0] <= now]
        self._pending = [p for p in self._pending if p[0] > now]
        for _, peer, reply in due:
            if peer.fd in self._peers:
                peer.send(reply)

    def close(self) -> None:
        for peer in list(self._peers.values()):
            if peer.sock is not None:
                peer.sock.close()
            else:
                with contextlib.suppress(OSError):
                    os.close(peer.fd)
        self._peers.clear()
        if self._slave_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._slave_fd)
            self._slave_fd = None
        self.listener.close()


def run(
    params: StageParams,
    host: str,
    port: int,
    realtime: bool,
    serial: bool,
    faults: list[tuple[Fault, float]],
    watchdog_s: float,
    seed: int,
    rt_priority: int | None = rtsched.BOARD_PRIORITY,
) -> int:
    """The `piezo-console emulator` process: serve until SIGTERM or SIGINT."""
    import signal

    board = Board(params, seed=seed, realtime=realtime, watchdog_s=watchdog_s)
    for fault, value in faults:
        board.inject(fault, value)
    server = EmulatorServer(board, host, port, serial)

    def stop(*_: object) -> None:
        server.running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    where = server.url + (f" serial://{server.serial_path}" if server.serial_path else "")
    mode = "realtime" if realtime else "lockstep"
    # A board keeps its clock whatever the host does: ask for real-time priority on one.
    sched = rtsched.make_realtime(rt_priority if realtime else None)
    clock = f"; {sched.describe()}" if realtime else ""
    print(f"piezo-console emulator: ready on {where} ({mode}){clock}", flush=True)
    server.serve_forever()
    c = board.counters
    print(
        f"piezo-console emulator: stopped after {c.frames} frames ({c.exchanges} exchanges, "
        f"{c.repeats} repeats, {c.bad_frames} bad, {c.watchdog_trips} watchdog trips, "
        f"{c.horizon_trips} horizon trips); its clock held {c.clock_holds} times for "
        f"{c.clock_held_s * 1e3:.0f} ms in all (the host did not run it)",
        flush=True,
    )
    return 0
