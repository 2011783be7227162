"""The audit log: every command, who sent it, when, and what came of it. Append-only JSON lines,
flushed at each entry."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

FILENAME = "audit.jsonl"  # in the data directory


class AuditLog:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("a", encoding="utf-8")
        self._lock = threading.Lock()
        self.path = path

    def record(self, client: str, command: str, result: str, **details: Any) -> None:
        entry = {
            "time": time.time(),
            "client": client,
            "command": command,
            "result": result,
            **details,
        }
        line = json.dumps(entry, default=str)
        with self._lock:
            if not self._file.closed:
                self._file.write(line + "\n")
                self._file.flush()

    def tail(self, count: int = 100) -> list[dict[str, Any]]:
        with self.path.open(encoding="utf-8") as f:
            lines = f.readlines()[-count:]
        return [json.loads(x) for x in lines if x.strip()]

    def close(self) -> None:
        with self._lock:
            self._file.close()
