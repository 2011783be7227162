"""Pickled objects down a pipe without ever blocking the writer, in multiprocessing's framing
(a 4-byte big-endian length, then the pickle), so the other end reads them with recv().

Both ends of the loop's pipes write this way: the server its commands (a request must not wait
on a loop that is slow to read) and the loop its events (a full pipe must never stop a tick).
What does not fit waits in a backlog for the next write or flush.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import struct
import time
from multiprocessing.connection import Connection

_LENGTH = struct.Struct("!i")


class PipeWriter:
    def __init__(self, conn: Connection) -> None:
        self._conn = conn
        self._fd = conn.fileno()
        os.set_blocking(self._fd, False)
        self._backlog = bytearray()

    @property
    def waiting(self) -> bool:
        """Bytes written but not yet taken by the pipe."""
        return bool(self._backlog)

    def write(self, obj: object) -> None:
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        self._backlog += _LENGTH.pack(len(data))
        self._backlog += data
        self.flush()

    def flush(self) -> bool:
        """Write what waits, as far as the pipe takes it; True if anything still waits."""
        buf = self._backlog
        while buf:
            try:
                written = os.write(self._fd, buf)
            except BlockingIOError:
                return True
            except OSError:
                buf.clear()  # the reader is gone (its watchdog, or our own end, deals with it)
                return False
            del buf[:written]
        return False

    def close(self, linger_s: float = 0.0) -> None:
        """Close, having tried for up to linger_s to write what still waits."""
        deadline = time.monotonic() + linger_s
        while self.flush() and time.monotonic() < deadline:
            time.sleep(0.001)
        with contextlib.suppress(OSError):
            self._conn.close()
