"""MAVLink telemetry logs (``.tlog``) as MAVProxy writes them, for MAVExplorer,
``mavlogdump.py`` and ``pymavlink.mavutil.mavlink_connection(path)``.

A tlog is a sequence of records, each an 8-byte big-endian unsigned count of
microseconds since the Unix epoch (wall clock, as MAVProxy stamps) followed by one raw
MAVLink frame (CRC and signature as they were on the wire). Sent and received frames go
into one file in the order they passed the link (a received frame once its link decoded
it), each stamped with when it passed the wire: a sent one as it is sent, a received one
with its arrival (``MavlinkLink.add_frame_tap``), so a frame that waited in its link's inbox
keeps the time it came. Each direction's stamps are in order; a frame sent while received
ones waited is written before them, with a later stamp.

    with TlogWriter("vehicle-1.tlog") as tlog:
        tlog.write(frame)

The disk is never written on the caller's thread: :meth:`TlogWriter.write` stamps the
frame and appends it to a bounded in-memory queue, and a thread of the writer's own writes
the file, so a MAVLink sender or receiver never waits on a stalled SD card or mount. The
tlog is a record and the mission goes on: while the queue holds ``max_bytes`` of records a
new frame is not kept but counted in :attr:`TlogWriter.dropped` (the service shows it as
``tlog.<vehicle>.dropped`` on diagnostics), as are frames a failed write lost
(:attr:`TlogWriter.failed` counts the failed writes). Records reach the file in the order
:meth:`~TlogWriter.write` took them. :meth:`~TlogWriter.close` writes what is queued within
its timeout; what is still queued then is counted as dropped, and a thread still held by the
disk closes the file when the write returns.
"""

from __future__ import annotations

import collections
import logging
import struct
import threading
import time
from pathlib import Path
from typing import Self

from robustloc.errors import ConfigError

_STAMP = struct.Struct(">Q")
#: records (stamp + frame) the queue may hold while the disk lags: 256 KiB, about 3000
#: frames of ~80 bytes, minutes of one vehicle's telemetry
MAX_QUEUED_BYTES = 256 * 1024
CLOSE_TIMEOUT = 2.0    # s close() waits for the queue to reach the file

log = logging.getLogger(__name__)


class TlogWriter:
    """Append MAVLink frames to a ``.tlog`` file (any thread; truncates an existing file)."""

    def __init__(self, path: str | Path, max_bytes: int = MAX_QUEUED_BYTES) -> None:
        self.path = Path(path)
        try:
            self._file = self.path.open("wb")
        except OSError as exc:
            raise ConfigError(f"cannot write the tlog {self.path}: {exc}") from exc
        self.max_bytes = max_bytes
        self._cond = threading.Condition()
        self._queue: collections.deque[bytes] = collections.deque()
        self._queued_bytes = 0    # the queue's records and those the thread is writing
        self._inflight = 0        # records the thread took from the queue and is writing
        self._closing = False
        self.frames = 0           # records written to the file
        self.dropped = 0          # frames not in the file: queue full, a failed write, closed
        self.failed = 0           # writes the file refused (OSError)
        self._thread = threading.Thread(target=self._run, name=f"tlog-{self.path.name}", daemon=True)
        self._thread.start()

    def write(self, frame: bytes, wall_time: float | None = None) -> None:
        """Queue one record: ``frame`` stamped ``wall_time`` (s since the epoch: when it
        passed the wire; now by default). Never waits on the disk."""
        with self._cond:
            stamp = _STAMP.pack(int((time.time() if wall_time is None else wall_time) * 1e6))
            record = stamp + bytes(frame)
            if self._closing:
                return
            if self._queued_bytes + len(record) > self.max_bytes:
                self.dropped += 1
                return
            self._queue.append(record)
            self._queued_bytes += len(record)
            self._cond.notify()

    @property
    def queued(self) -> int:
        """Records not yet in the file: queued, or being written."""
        with self._cond:
            return len(self._queue) + self._inflight

    def flush(self, timeout: float = CLOSE_TIMEOUT) -> bool:
        """Wait up to ``timeout`` s until every queued record is in the file (flushed to the
        OS); False if the disk held them longer."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._queue and not self._inflight, timeout)

    def close(self, timeout: float = CLOSE_TIMEOUT) -> None:
        """Write what is queued within ``timeout`` s, then close the file (idempotent).
        Records still queued then are counted in ``dropped``."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout)
        if self._thread.is_alive():
            with self._cond:
                self.dropped += len(self._queue)
                self._queued_bytes -= sum(map(len, self._queue))
                self._queue.clear()
            log.warning("tlog %s: the disk held a write for %.1f s; %d frames dropped in all",
                        self.path, timeout, self.dropped)

    def _run(self) -> None:
        batch: list[bytes] = []
        while True:
            with self._cond:
                # the batch just written leaves memory only now: the bound holds it too
                self._queued_bytes -= sum(map(len, batch))
                self._inflight = 0
                self._cond.notify_all()
                self._cond.wait_for(lambda: self._queue or self._closing)
                if not self._queue:
                    break
                batch = list(self._queue)
                self._queue.clear()
                self._inflight = len(batch)
            try:
                self._file.write(b"".join(batch))
                if not self._queue:   # caught up: the records go to the OS, not a buffer
                    self._file.flush()
                self.frames += len(batch)
            except OSError as exc:
                with self._cond:
                    self.dropped += len(batch)
                    self.failed += 1
                log.warning("tlog %s: write failed, %d frames lost: %s", self.path, len(batch), exc)
        try:
            self._file.close()
        except OSError as exc:
            log.warning("tlog %s: close failed: %s", self.path, exc)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
