"""MAVLink telemetry logs (``.tlog``) as MAVProxy writes them, for MAVExplorer,
``mavlogdump.py`` and ``pymavlink.mavutil.mavlink_connection(path)``.

A tlog is a sequence of records, each an 8-byte big-endian unsigned count of
microseconds since the Unix epoch (wall clock, as MAVProxy stamps) followed by one raw
MAVLink frame (CRC and signature as they were on the wire). Sent and received frames go
into one file in the order they passed.

    with TlogWriter("vehicle-1.tlog") as tlog:
        tlog.write(frame)
"""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path
from typing import Self

from robustloc.errors import ConfigError

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append MAVLink frames to a ``.tlog`` file (thread-safe; truncates an existing file)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._file = self.path.open("wb")
        except OSError as exc:
            raise ConfigError(f"cannot write the tlog {self.path}: {exc}") from exc
        self._lock = threading.Lock()
        self.frames = 0

    def write(self, frame: bytes, wall_time: float | None = None) -> None:
        """One record: ``frame`` stamped ``wall_time`` (s since the epoch; now by default)."""
        stamp = _STAMP.pack(int((time.time() if wall_time is None else wall_time) * 1e6))
        with self._lock:
            if self._file.closed:
                return
            self._file.write(stamp + bytes(frame))
            self.frames += 1

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
