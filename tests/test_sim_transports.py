"""The stand-in's MAVLink transports over real sockets and pymavlink's codec: the messages of
one UDP datagram are handed to the rover together, so its loop handles them in one pass with
no output between them, as Rover reads all a link has before its next scheduled task (a mode
flip MANUAL then GUIDED in one datagram shows in no heartbeat)."""

from __future__ import annotations

import queue
import socket
import threading

from conftest import free_port
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.sim.transports import MavutilTransport


def _frames(*build) -> bytes:
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    return b"".join(msg.pack(mav) for msg in build)


def test_a_datagrams_messages_are_handed_over_together_and_the_next_datagrams_apart():
    port = free_port("udp")
    got: queue.Queue = queue.Queue()
    t = MavutilTransport(f"udpin:127.0.0.1:{port}", 1, got.put)
    try:
        out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        modes = [M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, 0, 0, 0, 0, 0)
                 for mode in (0, 15)]
        out.sendto(_frames(*modes, M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)), ("127.0.0.1", port))
        batch = got.get(timeout=10)
        assert [m.get_type() for m in batch] == ["COMMAND_LONG", "COMMAND_LONG", "HEARTBEAT"], batch
        assert [m.param2 for m in batch[:2]] == [0, 15]
        out.sendto(_frames(modes[0]), ("127.0.0.1", port))
        out.sendto(_frames(modes[1]), ("127.0.0.1", port))
        seen = got.get(timeout=10)
        if len(seen) < 2:   # the second datagram read after the first was parsed: its own list
            seen = seen + got.get(timeout=10)
        assert [m.param2 for m in seen] == [0, 15]   # in their order either way
        out.close()
    finally:
        t.close()


def test_datagrams_queued_behind_a_batch_are_handed_over_one_datagram_each():
    """Datagrams that wait in the socket while the reader hands a batch over are not folded
    into the next one: reading the socket again for "the rest" made one batch of a whole
    stream of several-frame datagrams, handed to the rover only once the stream stopped."""
    port = free_port("udp")
    got: queue.Queue = queue.Queue()
    first, release = threading.Event(), threading.Event()

    def deliver(batch: list) -> None:
        got.put(batch)
        if not first.is_set():   # the first batch: the reader waits here while more arrive
            first.set()
            assert release.wait(30)

    t = MavutilTransport(f"udpin:127.0.0.1:{port}", 1, deliver)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
        out.sendto(_frames(hb), ("127.0.0.1", port))
        assert first.wait(10)
        pairs = 40
        for i in range(pairs):   # each datagram two frames (its seconds in custom_mode)
            out.sendto(_frames(M.MAVLink_heartbeat_message(6, 8, 0, 2 * i, 4, 3),
                               M.MAVLink_heartbeat_message(6, 8, 0, 2 * i + 1, 4, 3)), ("127.0.0.1", port))
        release.set()
        got.get(timeout=10)   # the first
        batches: list = []
        while sum(map(len, batches)) < 2 * pairs:
            batches.append(got.get(timeout=10))
        assert [[m.custom_mode for m in b] for b in batches] == [[2 * i, 2 * i + 1] for i in range(pairs)]
    finally:
        release.set()
        out.close()
        t.close()
