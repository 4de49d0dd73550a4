"""MavlinkLink over two real Zenoh sessions (tcp/127.0.0.1, scouting off)."""

from __future__ import annotations

import os
import struct
import threading
import time

import pytest
from conftest import wait_until

from robustloc.bridges.framing import TRUNCATED, load_dialect, split_datagram, split_frames
from robustloc.bridges.mavlink_link import LATE_ACCEPT, LATE_FRAME, FrameDelay, MavlinkLink, new_mavlink
from robustloc.errors import InputError, TransportError

MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_ARDUPILOTMEGA = 3


@pytest.fixture
def links(zenoh_pair):
    vehicle = MavlinkLink(zenoh_pair.a, 1, side="vehicle", source_system=1, source_component=1)
    gcs = MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=190)
    assert vehicle.wait_for_peer(5.0) and gcs.wait_for_peer(5.0)
    yield vehicle, gcs
    gcs.close()
    vehicle.close()


def heartbeat(link):
    return link.mav.heartbeat_encode(MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 15, 4)


def test_keys_follow_side(zenoh_session):
    with MavlinkLink(zenoh_session, 3, side="vehicle", prefix="fleet", source_system=3, source_component=1) as v:
        assert (v.tx_key, v.rx_key) == ("fleet/3/mavlink/out", "fleet/3/mavlink/in")
    with MavlinkLink(zenoh_session, 3, side="gcs", source_system=255, source_component=1) as g:
        assert (g.tx_key, g.rx_key) == ("robustloc/3/mavlink/in", "robustloc/3/mavlink/out")
    with pytest.raises(InputError):
        MavlinkLink(zenoh_session, 3, side="router", source_system=1, source_component=1)


def test_send_and_receive_both_ways(links):
    vehicle, gcs = links
    frame = vehicle.send(heartbeat(vehicle))
    assert frame[0] == 0xFD  # MAVLink 2
    msg = gcs.recv_match("HEARTBEAT", timeout=5.0)
    assert msg is not None
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
    assert msg.type == MAV_TYPE_GROUND_ROVER and msg.custom_mode == 15
    assert bytes(msg.get_msgbuf()) == frame  # raw frame crossed unchanged

    gcs.send(gcs.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    cmd = vehicle.recv_match("COMMAND_LONG", timeout=5.0)
    assert cmd is not None and cmd.command == 400 and cmd.param1 == 1.0 and cmd.get_srcSystem() == 255
    assert vehicle.stats["received"] == 1 and gcs.stats["received"] == 1


def test_callbacks_and_sequence_numbers(links):
    vehicle, gcs = links
    seen, done = [], threading.Event()

    def on_msg(msg):
        seen.append(msg.get_seq())
        if len(seen) == 5:
            done.set()

    gcs.add_callback(on_msg)
    for _ in range(5):
        vehicle.send(heartbeat(vehicle))
    assert done.wait(5.0)
    assert seen == [0, 1, 2, 3, 4]


def _unknown_id_frame(msgid: int = 0xABCDE) -> bytes:
    payload = b"\x01\x02\x03"
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 1, 1, msgid & 0xFFFF, msgid >> 16)
    return header + payload + b"\x00\x00"


def test_bad_frames_are_counted_and_dropped(links):
    vehicle, gcs = links
    good = vehicle.pack(heartbeat(vehicle))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    bad_payload = bytearray(good)
    bad_payload[12] ^= 0x55  # payload byte flipped: CRC no longer matches
    cases = {
        "bad_crc": [bytes(bad_crc), bytes(bad_payload)],
        "truncated": [good[:-3], good[:5]],
        "garbage": [b"\x00" + os.urandom(40).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")],
        "unknown_id": [_unknown_id_frame()],
    }
    for frames in cases.values():
        for frame in frames:
            vehicle.send_raw(frame)
    vehicle.send(heartbeat(vehicle))  # the link must still work after all that
    assert gcs.recv_match("HEARTBEAT", timeout=5.0) is not None
    stats = wait_until(lambda: (s := gcs.stats)["bad_crc"] >= 2 and s or None, 5.0)
    assert stats, gcs.stats
    for name, frames in cases.items():
        assert stats[name] == len(frames), (name, stats)
    assert stats["received"] == 1
    assert gcs.recv(timeout=0.05) is None  # nothing bad was queued


def test_several_frames_in_one_sample_are_split(links):
    vehicle, gcs = links
    blob = vehicle.pack(heartbeat(vehicle)) + vehicle.pack(vehicle.mav.system_time_encode(1, 2))
    chunks, used = split_frames(blob)
    assert used == len(blob) and [c.error for c in chunks] == [None, None]
    vehicle.send_raw(blob)
    assert gcs.recv_match("HEARTBEAT", timeout=5.0) is not None
    assert gcs.recv_match("SYSTEM_TIME", timeout=5.0) is not None


def test_a_datagram_completes_the_frame_the_one_before_cut_only_when_its_crc_holds():
    """split_datagram, the router's UDP reader: a held head joined to the next datagram when
    that decodes; else the head is one TRUNCATED and the datagram is split alone."""
    mav = new_mavlink(1, 1)
    dialect = load_dialect("ardupilotmega")
    beat = bytes(mav.heartbeat_encode(10, 3, 0, 15, 4).pack(mav))
    other = bytes(mav.system_time_encode(1, 2).pack(mav))
    chunks, held = split_datagram(b"", beat[:7], mav, dialect)
    assert chunks == [] and held == beat[:7]                       # incomplete: held, not counted yet
    chunks, held = split_datagram(held, beat[7:] + other[:3], mav, dialect)
    assert [(c.data, c.error) for c in chunks] == [(beat, None)] and held == other[:3]
    chunks, held = split_datagram(beat[:9], other, mav, dialect)   # a head the next does not complete
    assert [(c.data, c.error) for c in chunks] == [(beat[:9], TRUNCATED), (other, None)] and held == b""
    bad = bytearray(beat)
    bad[-1] ^= 0xFF
    chunks, held = split_datagram(bytes(bad[:7]), bytes(bad[7:]) + other, mav, dialect)   # joined, CRC fails
    assert chunks[0].error == TRUNCATED and chunks[-1].data == other and held == b""
    unknown = _unknown_id_frame()
    chunks, held = split_datagram(unknown[:6], unknown[6:], mav, dialect)   # no CRC to check: not joined
    assert chunks[0].error == TRUNCATED and held == b""


def test_callback_errors_do_not_kill_the_link(links):
    vehicle, gcs = links

    def broken(msg):
        raise RuntimeError("user bug")

    gcs.add_callback(broken)
    vehicle.send(heartbeat(vehicle))
    vehicle.send(heartbeat(vehicle))
    assert gcs.recv(timeout=5.0) is not None and gcs.recv(timeout=5.0) is not None
    assert gcs.stats["callback_errors"] == 2


def test_recv_timeout_and_closed_link(zenoh_session):
    link = MavlinkLink(zenoh_session, 1, side="gcs", source_system=255, source_component=1)
    assert link.recv(timeout=0.05) is None
    link.close()
    link.close()  # idempotent
    with pytest.raises(TransportError):
        link.send(heartbeat(link))
    with pytest.raises(InputError):
        link.send_raw("not bytes")  # type: ignore[arg-type]


def test_new_mavlink_builds_mavlink2():
    mav = new_mavlink(42, 7)
    frame = mav.heartbeat_encode(10, 3, 0, 0, 0).pack(mav)
    assert frame[0] == 0xFD and frame[5] == 42 and frame[6] == 7


def test_overflow_and_dropped_count_only_messages_really_lost(zenoh_pair):
    """``overflow``: messages discarded unread from a full recv queue; ``dropped``: samples
    the inbound queue had no room for. A link read through callbacks alone keeps no recv
    queue, so however much it receives, it loses nothing and counts nothing."""
    vehicle = MavlinkLink(zenoh_pair.a, 1, side="vehicle", source_system=1, source_component=1)
    reader = MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=190, queue_size=5,
                         inline=True)
    seen: list[int] = []
    listener = MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=191, queue_size=5,
                           inline=True, recv_queue=False)
    listener.add_callback(lambda msg: seen.append(msg.get_seq()))
    release = threading.Event()
    slow = MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=192, queue_size=3,
                       recv_queue=False)
    slow.add_callback(lambda msg: release.wait(10))
    links = (vehicle, reader, listener, slow)
    try:
        assert vehicle.wait_for_peer(5.0) and reader.wait_for_peer(5.0)
        assert wait_until(lambda: vehicle._matcher.matching_status.matching, 5.0)
        for _ in range(12):
            vehicle.send(heartbeat(vehicle))
        # the reader read nothing: the 7 oldest of 12 are lost, the 5 newest wait
        assert wait_until(lambda: reader.stats["received"] == 12, 5.0), reader.stats
        assert reader.stats["overflow"] == 7 and reader.stats["dropped"] == 0
        assert [reader.recv(timeout=1.0).get_seq() for _ in range(5)] == [7, 8, 9, 10, 11]
        assert reader.recv(timeout=0.05) is None
        # callbacks only: all 12 delivered, nothing queued, nothing counted as lost
        assert wait_until(lambda: len(seen) == 12, 5.0) and seen == list(range(12))
        assert listener.stats["overflow"] == 0 and listener.stats["dropped"] == 0
        with pytest.raises(InputError, match="recv_queue"):
            listener.recv(timeout=0.01)
        # a callback stuck on the first message: the inbound queue takes 3 more, the rest is dropped
        assert wait_until(lambda: slow.stats["dropped"] >= 8, 5.0), slow.stats
        release.set()
        assert wait_until(lambda: slow.stats["received"] + slow.stats["dropped"] == 12, 5.0), slow.stats
        assert slow.stats["dropped"] >= 8 and slow.stats["overflow"] == 0
    finally:
        release.set()
        for link in links:
            link.close()


def test_an_unbounded_inbox_loses_nothing_behind_a_slow_callback_stamps_arrivals_and_a_closed_link_calls_no_more(
        zenoh_pair):
    """``inbox_size=0``: a callback stuck on the first frame holds none back from Zenoh: the
    rest wait in the inbox (its depth in ``backlog``), none dropped although ``queue_size``
    is 2, and each is delivered in order with the arrival stamped as it came. A link closed
    with frames still queued delivers none of them (counted ``dropped``) and its worker
    ends; so does a bounded link's whose inbox was full at close."""
    vehicle = MavlinkLink(zenoh_pair.a, 1, side="vehicle", source_system=1, source_component=1)
    reader = MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=190, queue_size=2,
                         inbox_size=0, recv_queue=False)
    bounded = MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=191, queue_size=3,
                          recv_queue=False)
    release = threading.Event()
    seen: list[tuple[int, float]] = []

    def stuck(msg) -> None:
        seen.append((msg.get_seq(), reader.arrived))
        release.wait(10)

    reader.add_callback(stuck)
    bounded.add_callback(lambda msg: release.wait(10))
    links = (vehicle, reader, bounded)
    try:
        assert vehicle.wait_for_peer(5.0) and reader.wait_for_peer(5.0)
        assert wait_until(lambda: vehicle._matcher.matching_status.matching, 5.0)
        for _ in range(20):
            vehicle.send(heartbeat(vehicle))
        assert wait_until(lambda: reader.backlog["queued"] == 19, 5.0), reader.backlog
        assert reader.stats["dropped"] == 0 and reader.backlog["queued_max"] >= 19
        released = time.monotonic()
        release.set()
        assert wait_until(lambda: len(seen) == 20, 5.0), len(seen)
        assert [s for s, _ in seen] == list(range(20))
        # stamped as they came, not when the stuck callback let them through
        assert all(arrived < released for _, arrived in seen), (released, seen)
        assert [a for _, a in seen] == sorted(a for _, a in seen)
        release.clear()
        for _ in range(10):
            vehicle.send(heartbeat(vehicle))
        assert wait_until(lambda: reader.backlog["queued"] == 9, 5.0), reader.backlog
        assert wait_until(lambda: bounded.stats["dropped"] >= 1, 5.0), bounded.stats   # its inbox is full
        closers = [threading.Thread(target=link.close) for link in (reader, bounded)]
        for t in closers:
            t.start()
        assert wait_until(lambda: reader._closed.is_set() and bounded._closed.is_set(), 5.0)
        release.set()   # the callbacks in progress return; nothing more is delivered
        for t in closers:
            t.join(10)
        assert not reader._worker.is_alive() and not bounded._worker.is_alive()
        assert len(seen) == 21 and reader.stats["dropped"] == 9, (len(seen), reader.stats)
        # a sample from a Zenoh callback that outlived the undeclare: counted, not left queued
        reader._to_inbox((vehicle.pack(heartbeat(vehicle)), False, time.monotonic(), False))
        assert reader.stats["dropped"] == 10 and reader.backlog["queued"] == 0, (reader.stats, reader.backlog)
    finally:
        release.set()
        for link in links:
            link.close()


def test_frame_delay_tells_an_outages_frames_from_live_ones_and_takes_a_stepped_clock():
    """Delays are judged against the least seen (the hosts' clock offset cancels): a frame
    LATE_FRAME s later than that is late; late ones for LATE_ACCEPT s in a row are the new
    normal (the vehicle host's clock stepped); an unstamped frame is never late."""
    d = FrameDelay()
    offset = -40.0   # the vehicle's host clock 40 s ahead of ours
    assert not d.late(100.0 - offset, 100.0 + 0.02)        # first: the least delay
    assert not d.late(101.0 - offset, 101.0 + 0.02 + LATE_FRAME / 2)
    assert d.late(95.0 - offset, 102.0)                     # sent 7 s ago: an outage's frame
    assert not d.late(102.0 - offset, 102.03)               # live again
    assert not d.late(None, 103.0)
    # its clock steps back 10 s: late until LATE_ACCEPT s have passed, then live
    t = 104.0
    assert d.late(t - 10.0 - offset, t)
    while t + 0.5 < 104.0 + LATE_ACCEPT:
        t += 0.5
        assert d.late(t - 10.0 - offset, t)
    assert not d.late(t + 0.5 - 10.0 - offset, t + 0.5)
    assert not d.late(t + 1.0 - 10.0 - offset, t + 1.0)


def test_a_ground_station_started_beside_a_running_vehicle_gets_none_of_its_old_frames(zenoh_pair):
    """The vehicle side caches its frames for a ground station that missed some; one that
    starts (or restarts) beside it must not be handed that cache: its old heartbeats would
    read as the vehicle's state now. Several of the publisher's sequence heartbeats pass
    before the first live frame (a restarted service meets them first under load)."""
    from robustloc.bridges.mavlink_link import MISS_HEARTBEAT

    vehicle = MavlinkLink(zenoh_pair.a, 1, side="vehicle", source_system=1, source_component=1)
    try:
        for ms in range(50):   # frames no ground station heard, kept in the vehicle's cache
            vehicle.send(vehicle.mav.system_time_encode(0, ms))
        gcs = MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=190)
        try:
            heard: list[int] = []
            gcs.add_callback(lambda msg: heard.append(msg.time_boot_ms))
            # publisher detection and several sequence heartbeats: when the whole cache would come
            assert gcs.wait_for_peer(10)
            threading.Event().wait(4 * MISS_HEARTBEAT)
            vehicle.send(vehicle.mav.system_time_encode(0, 1000))   # a live frame
            assert wait_until(lambda: 1000 in heard, 10), heard
            assert heard == [1000], heard
        finally:
            gcs.close()
    finally:
        vehicle.close()


def test_frames_refused_at_the_inbox_bound_are_said_every_ten_seconds_while_it_lasts(zenoh_session, caplog):
    """A link whose inbox stays at its byte bound (its thread never takes a frame) refuses a
    frame a second for 35 s of arrivals: the warning comes again every 10 s of refusals with
    the count so far, not only once for the whole stall (each refusal pushed the next warning
    10 s past itself, so a steady stream of refusals was said once)."""
    link = MavlinkLink(zenoh_session, 1, side="gcs", source_system=255, source_component=190,
                       recv_queue=False, inbox_size=0, inbox_bytes=1)
    try:
        frame = bytes(link.mav.local_position_ned_encode(1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(link.mav))
        with caplog.at_level("WARNING", logger="robustloc.bridges.mavlink_link"):
            for second in range(36):   # the arrivals a Zenoh callback stamps, one a second
                link._to_inbox((frame, False, 1000.0 + second, 0.0, False))
        said = [r.getMessage() for r in caplog.records if "frames refused" in r.getMessage()]
        assert link.stats["inbox_full"] == 36
        assert len(said) == 4, said   # at 0, 11, 22 and 33 s
        assert said[-1].endswith("(34 so far)"), said
    finally:
        link.close()


def test_heartbeats_waiting_undecoded_are_told_by_their_arrival_until_their_turn(zenoh_pair):
    """A callback stuck on the first frame (the service's link thread waiting for room in
    a full queue): the watched component's heartbeats that arrived behind it are listed with
    their arrivals, the one being handled first, in order; not a position, not another
    component's heartbeat. One whose header says HEARTBEAT but whose CRC is bad is listed
    while it waits (its header is all that is read), then dropped at its turn, never
    delivered; once the thread has caught up nothing is listed."""
    vehicle = MavlinkLink(zenoh_pair.a, 1, side="vehicle", source_system=1, source_component=1)
    reader = MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=190, inbox_size=0,
                         recv_queue=False)
    reader.watch_heartbeats(1)
    release = threading.Event()
    seen: list[tuple[str, int, float]] = []

    def stuck(msg) -> None:
        seen.append((msg.get_type(), msg.get_srcComponent(), reader.arrived))
        release.wait(10)

    reader.add_callback(stuck)
    camera = new_mavlink(1, 100)   # a companion's component on the vehicle's system id
    try:
        assert vehicle.wait_for_peer(5.0) and reader.wait_for_peer(5.0)
        assert wait_until(lambda: vehicle._matcher.matching_status.matching, 5.0)
        assert reader.undelivered_heartbeats() == ()
        vehicle.send(heartbeat(vehicle))
        assert wait_until(lambda: len(seen) == 1, 5.0)   # stuck on it
        vehicle.send(vehicle.mav.local_position_ned_encode(1000, 0, 0, 0, 0, 0, 0))
        vehicle.send_raw(heartbeat(vehicle).pack(camera))
        vehicle.send(heartbeat(vehicle))
        bad = bytearray(vehicle.pack(heartbeat(vehicle)))
        bad[-1] ^= 0xFF
        vehicle.send_raw(bytes(bad))
        assert wait_until(lambda: reader.backlog["queued"] == 4, 5.0), reader.backlog
        waiting = reader.undelivered_heartbeats()
        assert len(waiting) == 3 and list(waiting) == sorted(waiting), waiting
        assert waiting[0] == seen[0][2] and reader.undelivered_since() == waiting[0]
        release.set()
        assert wait_until(lambda: len(seen) == 4 and reader.stats["bad_crc"] == 1, 5.0), (seen, reader.stats)
        assert reader.undelivered_heartbeats() == ()
        autopilot = [a for kind, comp, a in seen if kind == "HEARTBEAT" and comp == 1]
        assert autopilot == list(waiting[:2])   # the two good ones, as they had been listed
        assert waiting[2] > autopilot[-1]       # the bad one came last and was never delivered
    finally:
        release.set()
        reader.close()
        vehicle.close()
