"""Mirror one vehicle's Zenoh MAVLink keys to a UDP/TCP endpoint and back.

Like mavlink-router: raw frames both ways, never re-encoded, so MAVLink 2 signatures
survive. The endpoint is a pymavlink connection string:

- ``udpout:HOST:PORT`` send to a ground station listening there (MAVProxy ``--master=udpin:...``,
  QGroundControl listens on 14550); replies come back to our ephemeral port.
- ``udpin:HOST:PORT`` listen; reply to every client that has sent us a datagram.
- ``tcp:HOST:PORT`` connect; ``tcpin:HOST:PORT`` listen for one client.

``endpoint_role="gcs"`` (default): the endpoint is a ground station; frames on
``<prefix>/<v>/mavlink/out`` go to it, frames from it are published on ``/mavlink/in``.
``endpoint_role="vehicle"``: the endpoint is a vehicle (e.g. ArduPilot SITL on UDP); its
frames are published on ``/out`` (numbered and cached, as every vehicle side's:
:class:`~robustloc.bridges.mavlink_link.OutPublisher`) and frames on ``/in`` are
sent to it.

Frames from the endpoint are checked (framing, CRC for message ids the dialect knows);
bad ones are counted and dropped. Unknown message ids are forwarded unchanged.
"""

from __future__ import annotations

import logging
import queue
import select
import threading
import time
from typing import Any

import zenoh
from pymavlink import mavutil

from robustloc.bridges import keys
from robustloc.bridges.framing import (BAD_CRC, GARBAGE, TRUNCATED, UNKNOWN_ID, decode_frame, load_dialect, new_mavlink,
                                       split_datagram, split_frames)
from robustloc.bridges.mavlink_link import OutPublisher
from robustloc.errors import InputError, TransportError

logger = logging.getLogger(__name__)

ENDPOINT_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
ENDPOINT_ROLES = ("gcs", "vehicle")
#: s the endpoint may be idle (no datagram) with a frame cut short held for the next one to
#: complete (:func:`~robustloc.bridges.framing.split_datagram`) before it is counted truncated:
#: a serial-to-UDP bridge sends a frame's rest within milliseconds
HELD_IDLE_S = 1.0


def check_endpoint(endpoint: str) -> tuple[str, str, int]:
    """Split ``scheme:host:port`` and validate it; raises :class:`InputError`."""
    parts = endpoint.split(":") if isinstance(endpoint, str) else []
    if len(parts) != 3 or parts[0] not in ENDPOINT_SCHEMES or not parts[1] or "/" in parts[1]:
        raise InputError(f"endpoint {endpoint!r} must look like udpout:127.0.0.1:14550 "
                         f"(schemes: {', '.join(ENDPOINT_SCHEMES)})")
    try:
        port = int(parts[2])
    except ValueError as exc:
        raise InputError(f"endpoint {endpoint!r} has a non-numeric port") from exc
    if not 0 < port < 65536:
        raise InputError(f"endpoint {endpoint!r} port out of range")
    return parts[0], parts[1], port


class UdpRouter:
    """Forward raw MAVLink frames between Zenoh and one UDP/TCP endpoint.

    session: open ``zenoh.Session`` (not closed here). vehicle: system id in the key.
    endpoint: pymavlink connection string. endpoint_role: "gcs" or "vehicle" (see module doc).
    Use ``with UdpRouter(...) as router:`` or :meth:`start` / :meth:`stop`.
    """

    COUNTERS = ("to_endpoint", "from_endpoint", BAD_CRC, TRUNCATED, GARBAGE, UNKNOWN_ID, "dropped", "write_errors")

    def __init__(self, session: zenoh.Session, vehicle: int, endpoint: str, *, prefix: str = keys.DEFAULT_PREFIX,
                 endpoint_role: str = "gcs", dialect: str = "ardupilotmega", queue_size: int = 1000) -> None:
        if endpoint_role not in ENDPOINT_ROLES:
            raise InputError(f"endpoint_role must be one of {ENDPOINT_ROLES}, got {endpoint_role!r}")
        self.scheme, _, _ = check_endpoint(endpoint)
        self.session = session
        self.vehicle = keys.check_vehicle(vehicle)
        self.prefix = keys.check_prefix(prefix)
        self.endpoint = endpoint
        self.endpoint_role = endpoint_role
        out_key, in_key = keys.mavlink_out(prefix, vehicle), keys.mavlink_in(prefix, vehicle)
        # zenoh key read and forwarded to the endpoint / key the endpoint's frames go to
        self.zenoh_rx, self.zenoh_tx = (out_key, in_key) if endpoint_role == "gcs" else (in_key, out_key)
        self._dialect = load_dialect(dialect)
        self._checker = new_mavlink(0, 0, self._dialect)  # CRC check only, no signing
        self._stream = self.scheme in ("tcp", "tcpin")
        self._outbox: queue.Queue[bytes | None] = queue.Queue(maxsize=queue_size)
        self._stats = dict.fromkeys(self.COUNTERS, 0)
        self._lock = threading.Lock()
        self._io_lock = threading.Lock()
        self._stop = threading.Event()
        self._conn: Any = None
        self._publisher: Any = None
        self._subscriber: Any = None
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------ lifecycle

    def start(self) -> "UdpRouter":
        if self._conn is not None:
            return self
        try:
            self._conn = mavutil.mavlink_connection(self.endpoint, source_system=255, retries=1, reconnect_delay=0.5)
        except (OSError, ValueError) as exc:
            raise TransportError(f"cannot open MAVLink endpoint {self.endpoint}: {exc}") from exc
        try:
            if self.endpoint_role == "vehicle":   # an autopilot's frames: cached for a ground station that misses some
                self._publisher = OutPublisher(self.session, self.zenoh_tx)
            else:
                self._publisher = self.session.declare_publisher(self.zenoh_tx,
                                                                 encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)
            self._subscriber = self.session.declare_subscriber(self.zenoh_rx, self._on_sample)
        except zenoh.ZError as exc:
            self._conn.close()
            self._conn = None
            raise TransportError(f"cannot declare zenoh keys for vehicle {self.vehicle}: {exc}") from exc
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._read_endpoint, name=f"router-read-{self.vehicle}", daemon=True),
            threading.Thread(target=self._write_endpoint, name=f"router-write-{self.vehicle}", daemon=True),
        ]
        for t in self._threads:
            t.start()
        logger.info("router vehicle %d: zenoh %s -> %s -> zenoh %s (endpoint is %s)", self.vehicle, self.zenoh_rx,
                    self.endpoint, self.zenoh_tx, self.endpoint_role)
        return self

    def stop(self) -> None:
        if self._conn is None:
            return
        self._stop.set()
        self._undeclare(self._subscriber)
        try:
            self._outbox.put_nowait(None)
        except queue.Full:
            pass
        for t in self._threads:
            t.join(timeout=5.0)
        self._undeclare(self._publisher)
        with self._io_lock:
            self._conn.close()
        self._conn = None
        logger.info("router vehicle %d stopped: %s", self.vehicle, self.stats)

    @staticmethod
    def _undeclare(entity: Any) -> None:
        try:
            entity.undeclare()
        except (zenoh.ZError, RuntimeError) as exc:  # session already closed / entity busy
            logger.debug("undeclare failed: %s", exc)

    def __enter__(self) -> "UdpRouter":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def stats(self) -> dict[str, int]:
        """Copy of the counters: to_endpoint, from_endpoint, bad_crc, truncated, garbage, ..."""
        with self._lock:
            return dict(self._stats)

    # ------------------------------------------------------------ internals

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._stats[name] = self._stats.get(name, 0) + n

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._outbox.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            self._count("dropped")

    def _write_endpoint(self) -> None:
        while True:
            data = self._outbox.get()
            if data is None or self._stop.is_set():
                return
            try:
                with self._io_lock:
                    self._conn.write(data)
                self._count("to_endpoint")
            except OSError as exc:
                self._count("write_errors")
                logger.debug("write to %s failed: %s", self.endpoint, exc)

    def _read_endpoint(self) -> None:
        pending, held, held_at = bytearray(), b"", 0.0
        while not self._stop.is_set():
            fd = getattr(self._conn, "fd", None)
            try:
                ready, _, _ = select.select([fd], [], [], 0.2) if fd is not None else ([True], [], [])
            except (OSError, ValueError):
                ready = []
                if self._stop.wait(0.2):
                    return
            if not ready:
                if held and time.monotonic() - held_at > HELD_IDLE_S:
                    # no datagram came to complete it: the vehicle went quiet after a frame cut short
                    self._forward_from_endpoint(held, TRUNCATED)
                    held = b""
                continue
            try:
                with self._io_lock:
                    data = self._conn.recv(65536)
            except OSError as exc:
                logger.debug("read from %s failed: %s", self.endpoint, exc)
                if self._stop.wait(0.2):
                    return
                continue
            if not data:
                if fd is None and self._stop.wait(0.01):
                    return
                continue
            if isinstance(data, str):
                data = data.encode("latin-1")
            if self._stream:
                pending.extend(data)
                chunks, used = split_frames(pending, final=False)
                del pending[:used]
            else:   # a frame may end in the next datagram: the end held for it
                chunks, held = split_datagram(held, bytes(data), self._checker, self._dialect)
                held_at = time.monotonic()
            for chunk in chunks:
                self._forward_from_endpoint(chunk.data, chunk.error)

    def _forward_from_endpoint(self, frame: bytes, error: str | None) -> None:
        if error is None:
            _, error = decode_frame(self._checker, self._dialect, frame)
            if error == UNKNOWN_ID:  # not ours to judge: forward unchanged
                self._count(UNKNOWN_ID)
                error = None
        if error is not None:
            self._count(error)
            return
        try:
            self._publisher.put(frame)
            self._count("from_endpoint")
        except zenoh.ZError as exc:
            logger.warning("cannot publish on %s: %s", self.zenoh_tx, exc)


#: the router also speaks TCP; this name reads better for that case
Router = UdpRouter
