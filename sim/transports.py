"""Where the SITL rover's MAVLink goes and comes from: its transports.

- :class:`MavutilTransport`: a pymavlink ``mavutil`` connection (UDP/TCP, e.g.
  ``udpout:127.0.0.1:14550`` for MAVProxy or QGroundControl), signed when the SITL signs;
- :class:`ZenohTransport`: MAVLink over Zenoh through
  :class:`robustloc.bridges.mavlink_link.MavlinkLink` (vehicle side, optionally signed).

Both frame MAVLink 2 (ardupilotmega dialect) from component 1 (autopilot) and hand the
parsed received messages to a ``deliver`` callback (any thread), as a list of those read
together: a datagram's messages in one list, which the rover handles in one pass, as Rover's
loop reads all a link has before its next scheduled task (a mode flip in one datagram shows
in no heartbeat). Several may be active at once: the rover sends every output to all of them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.signing import clock_timestamp, load_key, trust_timestamps_only_when_signed
from robustloc.errors import TransportError

logger = logging.getLogger(__name__)


def _msg_name(msg_id: int) -> str:
    cls = M.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else ""


class Transport(Protocol):
    """Where the rover's MAVLink goes: anything with ``send(msg)`` (a pymavlink message)."""

    def send(self, msg: Any) -> None: ...


Inbox = Callable[[list[Any]], None]   # the messages read together, in their order


class MavutilTransport:
    """A pymavlink ``mavutil`` connection (``udpout:``, ``udpin:``, ``tcp:``, ``tcpin:`` ...).

    Frames are MAVLink 2 (ardupilotmega dialect) from ``source_system``/``component``. A
    reader thread hands the parsed messages to ``deliver``: each with those already read
    (the rest of its datagram) in one list.
    """

    def __init__(self, device: str, source_system: int, deliver: Inbox, signing: Any = None,
                 component: int = M.MAV_COMP_ID_AUTOPILOT1) -> None:
        try:
            conn = mavutil.mavlink_connection(device, source_system=source_system,
                                              source_component=component, autoreconnect=True)
        except (OSError, ValueError) as exc:
            raise TransportError(f"cannot open MAVLink connection {device!r}: {exc}") from exc
        # MAVLink 2 on this connection only, without flipping mavutil's process-wide dialect
        conn.mav = M.MAVLink(conn, srcSystem=source_system, srcComponent=component)
        conn.mav.robust_parsing = True
        conn.WIRE_PROTOCOL_VERSION = "2.0"
        conn.first_byte = False
        if signing is not None:
            # pymavlink's own signing: outgoing frames signed, incoming ones without a valid
            # signature come back as BAD_DATA (dropped below) unless their type is allowed
            allowed = frozenset(signing.allow_unsigned)
            conn.setup_signing(load_key(signing.key_file), sign_outgoing=signing.sign_outgoing,
                               allow_unsigned_callback=lambda _mav, msg_id: _msg_name(msg_id) in allowed,
                               initial_timestamp=clock_timestamp(), link_id=signing.link_id)
            trust_timestamps_only_when_signed(conn.mav)
        self.device = device
        self.conn = conn
        self._deliver = deliver
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._read, name=f"sim-mavutil-{device}", daemon=True)
        self._thread.start()

    def __repr__(self) -> str:
        return f"MavutilTransport({self.device!r})"

    def _read(self) -> None:
        while not self._closed.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
            except (OSError, ValueError) as exc:
                if self._closed.is_set():
                    return
                logger.debug("%s: receive error %s", self.device, exc)
                time.sleep(0.05)
                continue
            if msg is None:
                continue
            batch = [msg]
            # the rest of what was read with it (its datagram, in the parser's buffer): parsed
            # now, handed over together. Not through recv_match, which reads the socket again: a
            # stream of datagrams of several frames then grew one batch for as long as it lasted,
            # and the rover got none of it (Rover reads what its port holds when its loop looks)
            while self.conn.mav.buf_len() > 0:
                try:
                    more = self.conn.mav.parse_char(b"")
                except ValueError as exc:
                    logger.debug("%s: receive error %s", self.device, exc)
                    break
                if more is None:
                    break
                self.conn.post_message(more)   # as mavutil's recv_msg does with each
                batch.append(more)
            batch = [m for m in batch if m.get_type() != "BAD_DATA"]
            if batch:
                self._deliver(batch)

    def send(self, msg: Any) -> None:
        if self._closed.is_set():
            return
        with self._lock:
            self.conn.mav.send(msg)

    def set_source_system(self, system: int) -> None:
        """Frames from ``system`` from now on (a reboot after SYSID_THISMAV changed)."""
        with self._lock:
            self.conn.mav.srcSystem = system
            self.conn.source_system = system

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=1.0)
        with self._lock:
            try:
                self.conn.close()
            except OSError as exc:
                logger.debug("close %s: %s", self.device, exc)


class ZenohTransport:
    """MAVLink over Zenoh through :class:`robustloc.bridges.mavlink_link.MavlinkLink` (vehicle side)."""

    def __init__(self, session: Any, vehicle: int, deliver: Inbox, *, system: int | None = None,
                 prefix: str = "robustloc", signing: Any = None, component: int = M.MAV_COMP_ID_AUTOPILOT1) -> None:
        """``vehicle``: the key the frames go on; ``system``, ``component``: their MAVLink
        system id (default ``vehicle``) and component id (the autopilot's)."""
        self.link = MavlinkLink(session, vehicle, side="vehicle", prefix=prefix,
                                source_system=vehicle if system is None else system,
                                source_component=component, signing=signing, recv_queue=False)
        self.link.add_callback(lambda msg: deliver([msg]))   # a Zenoh sample: one frame

    def __repr__(self) -> str:
        return "ZenohTransport()"

    def send(self, msg: Any) -> None:
        self.link.send(msg)

    def set_source_system(self, system: int) -> None:
        self.link.set_source_system(system)

    def close(self) -> None:
        self.link.close()
