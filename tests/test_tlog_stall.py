"""A tlog whose disk stalls (a FIFO nobody reads, as a stuck SD card or network mount
would): the MAVLink link's threads and the service's worker never wait on it; what the
bounded queue cannot hold is counted, what reaches the file is in order, and closing
takes a bounded time."""

from __future__ import annotations

import os
import struct
import threading
import time

import zenoh
from conftest import wait_until
from test_service import Mission

from robustloc.bridges import keys
from robustloc.bridges.framing import decode_frame, load_dialect, new_mavlink
from robustloc.bridges.tlog import TlogWriter
from robustloc.service.daemon import Service

DIALECT = load_dialect("ardupilotmega")


def stalled_fifo(path):
    """A FIFO at ``path`` with a reader that reads nothing until drained: its fd."""
    os.mkfifo(path)
    return os.open(path, os.O_RDONLY | os.O_NONBLOCK)


def drain(fd) -> tuple[threading.Thread, bytearray]:
    """Read ``fd`` to EOF on a thread of its own (the disk back)."""
    os.set_blocking(fd, True)
    out = bytearray()

    def run():
        while chunk := os.read(fd, 65536):
            out.extend(chunk)
        os.close(fd)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def records(data: bytes) -> list[tuple[int, bytes]]:
    """(stamp µs, MAVLink 2 frame) of each tlog record (unsigned frames)."""
    out, i = [], 0
    while i < len(data):
        stamp, = struct.unpack_from(">Q", data, i)
        assert data[i + 8] == 0xFD, "a record is a MAVLink 2 frame"
        n = 8 + 12 + data[i + 9]
        out.append((stamp, bytes(data[i + 8:i + n])))
        i += n
    assert i == len(data), "no partial record"
    return out


def test_write_never_waits_on_a_stalled_disk_and_counts_what_it_cannot_keep(tmp_path):
    path = tmp_path / "x.tlog"
    fd = stalled_fifo(path)
    mav = new_mavlink(245, 191, DIALECT)
    frame = bytes(mav.statustext_encode(6, b"x" * 50).pack(mav))
    n = 8000   # far beyond the pipe (64 KiB) + the file's buffer + the queue (max_bytes)
    tlog = TlogWriter(path, max_bytes=64 * 1024)
    done = threading.Event()

    def burst():
        for i in range(n):
            tlog.write(frame, wall_time=float(i))   # the stamp numbers the frame
        done.set()
    threading.Thread(target=burst, daemon=True).start()
    assert done.wait(20), "write() waited on the disk"
    # the queue overflowed (the frames kept may all fit the pipe and the file's buffer, as when
    # the burst outran the writer's thread on a loaded machine, so nothing need still be queued)
    assert tlog.dropped > 0
    reader, data = drain(fd)
    assert tlog.flush(20)
    tlog.close()
    reader.join(10)
    stamps = [s // 10**6 for s, _f in records(bytes(data))]
    # in the order written (the gaps: while the queue was full), every frame not there counted
    assert stamps == sorted(set(stamps)) and len(stamps) + tlog.dropped == n
    assert tlog.frames == len(stamps) and tlog.failed == 0


def test_close_with_the_disk_still_stalled_returns_in_bounded_time(tmp_path):
    path = tmp_path / "x.tlog"
    fd = stalled_fifo(path)
    mav = new_mavlink(245, 191, DIALECT)
    frame = bytes(mav.statustext_encode(6, b"y" * 50).pack(mav))
    tlog = TlogWriter(path)
    for _ in range(3000):
        tlog.write(frame)
    assert wait_until(lambda: tlog._inflight > 0, 5)   # the thread took them: the pipe holds it
    for _ in range(500):   # queued behind the held write
        tlog.write(frame)
    queued, dropped = tlog.queued, tlog.dropped
    t0 = time.monotonic()
    tlog.close(timeout=0.5)
    assert time.monotonic() - t0 < 5
    # the queue is counted as dropped; the batch the disk holds is written if it comes back
    assert dropped < tlog.dropped <= dropped + queued
    tlog.write(frame)   # after close: ignored, not queued
    assert tlog.dropped + tlog.queued == 3500 - tlog.frames
    reader, data = drain(fd)   # the disk comes back: the held write ends, the file closes
    reader.join(10)
    assert not reader.is_alive() and len(records(bytes(data))) == tlog.frames
    assert tlog.frames + tlog.dropped == 3500 and tlog.queued == 0


def test_service_heartbeats_and_receives_while_its_tlog_is_stalled(tmp_path):
    m = Mission(tmp_path, steps=5)
    tlogs = tmp_path / "tlogs"
    tlogs.mkdir()
    fd = stalled_fifo(tlogs / "vehicle-1.tlog")
    vmav = new_mavlink(1, 1, DIALECT)
    frames = [bytes(vmav.statustext_encode(6, f"burst {i:05d} ".encode().ljust(50, b"z")).pack(vmav))
              for i in range(8000)]
    gmav = new_mavlink(1, 1, DIALECT)
    beats: list[float] = []
    lock = threading.Lock()

    def on_frame(sample):   # the service's frames, as the vehicle's side of Zenoh sees them
        with lock:
            msg, error = decode_frame(gmav, DIALECT, sample.payload.to_bytes())
        if error is None and msg.get_type() == "HEARTBEAT":
            beats.append(time.monotonic())

    wire = m.pair.b.declare_subscriber(keys.mavlink_in("robustloc", 1), on_frame)
    # BLOCK: under load Zenoh's default (DROP) may lose some of a burst before the link sees it
    out = m.pair.b.declare_publisher(keys.mavlink_out("robustloc", 1), congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        with Service(m.config, session=m.pair.a, tlog_dir=tlogs) as svc:
            assert wait_until(lambda: beats, 10)
            for f in frames:   # the vehicle's burst: each frame through the link's thread and its tap
                out.put(f)
            assert wait_until(lambda: svc.links[1].stats.get("received", 0) >= len(frames), 60), \
                f"the link's thread waited on the tlog: {svc.links[1].stats.get('received', 0)} received"
            assert wait_until(lambda: svc.core.diagnostics().counters.get("tlog.1.dropped", 0) > 0, 10)
            stalled = time.monotonic()
            tlog = svc._tlogs[1]
            # the service's own heartbeat (its worker's watchdog) goes on, the disk still stalled
            assert wait_until(lambda: len([t for t in beats if t > stalled]) >= 2, 10)
            reader, data = drain(fd)
        reader.join(10)
    finally:
        out.undeclare()
        wire.undeclare()
        m.close()
    texts = []
    for _stamp, frame in records(bytes(data)):
        msg, error = decode_frame(vmav, DIALECT, frame)
        assert error is None
        if msg.get_type() == "STATUSTEXT":
            texts.append(int(msg.text.split()[1]))
    kept = records(bytes(data))
    stamps = [s for s, _f in kept]
    # each direction's stamps in order: a received frame is stamped with its arrival, so one
    # the service sent while received ones waited in the link's inbox is written before them
    # with a later stamp
    for system in (1, m.config.system_id):
        mine = [s for s, f in kept if f[5] == system]
        assert mine == sorted(mine), f"records of system {system} in the order they passed"
    assert {f[5] for _s, f in kept} <= {1, m.config.system_id}
    assert texts == sorted(set(texts)) and 0 < len(texts) < len(frames)
    assert len(frames) - len(texts) <= tlog.dropped, "every frame not in the tlog is counted"
    assert tlog.frames == len(stamps)


def test_a_write_the_file_refuses_is_counted_and_the_writer_goes_on(tmp_path):
    mav = new_mavlink(245, 191, DIALECT)
    frame = bytes(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav))
    tlog = TlogWriter("/dev/full")   # every write: ENOSPC, as a full disk
    for _ in range(10):
        tlog.write(frame)
    assert tlog.flush(10)
    assert tlog.failed >= 1 and tlog.dropped == 10 and tlog.frames == 0
    tlog.write(frame)   # the thread is still there: the next frame is tried anew
    assert tlog.flush(10) and tlog.dropped == 11
    tlog.close()


def test_a_received_frame_held_in_the_links_inbox_is_stamped_with_its_arrival(tmp_path):
    """The link's thread held (a consumer on it) while a vehicle's frame arrives: the frame
    waits in the inbox, is decoded 1.5 s later, and its tlog record carries when it came,
    not when it was decoded."""
    from test_link_backlog import SlowConsumer

    m = Mission(tmp_path, steps=5)
    tlogs = tmp_path / "tlogs"
    vmav = new_mavlink(1, 1, DIALECT)
    frames = [bytes(vmav.statustext_encode(6, f"held {i}".encode()).pack(vmav)) for i in range(2)]
    out = m.pair.b.declare_publisher(keys.mavlink_out("robustloc", 1))
    try:
        with Service(m.config, session=m.pair.a, tlog_dir=tlogs) as svc:
            link = svc.links[1]
            consumer = SlowConsumer(link)
            assert wait_until(lambda: out.matching_status.matching, 10)
            consumer.stall()
            out.put(frames[0])   # the thread is held on it
            assert consumer.held.wait(10), "the link's thread never took a message"
            before = time.time()
            out.put(frames[1])   # waits in the inbox behind the held thread
            assert wait_until(lambda: link.backlog["queued"] > 0, 10), link.backlog
            after = time.time()
            time.sleep(1.5)   # the hold under test: the frame stays undecoded this long
            released = time.time()
            consumer.resume()
            assert wait_until(lambda: link.backlog["queued"] == 0, 10), link.backlog
    finally:
        out.undeclare()
        m.close()
    stamped = [s / 1e6 for s, f in records((tlogs / "vehicle-1.tlog").read_bytes()) if f == frames[1]]
    assert len(stamped) == 1, stamped
    assert before - 0.01 <= stamped[0] <= after + 0.01, (before, stamped[0], after)
    assert released - stamped[0] > 1.4, (released, stamped[0])
