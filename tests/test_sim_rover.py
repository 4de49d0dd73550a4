"""SITL rover over real UDP with a real pymavlink client."""

from __future__ import annotations

import json
import math
import queue
import socket
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import wait_until
from robustloc.errors import ConfigError, InputError
from robustloc.sim.ardupilot import GUIDED, HOLD, MANUAL, POSITION_ONLY_MASK
from robustloc.sim.params import default_params
from robustloc.sim.protocol import BOOT_SECONDS, Rover
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle
from robustloc.sim.telemetry import latlon

PAPER = PRESETS["paper-2016"]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Gcs:
    """A pymavlink ground station on ``device``: own heartbeat at 4 Hz, every received message kept.

    ``recv(type, cond, timeout, since)`` finds the first matching message received at or
    after history index ``since`` (default: the cursor, set when a message is sent and
    moved past each message found).
    """

    def __init__(self, device: str, sysid: int = 255, compid: int = 190) -> None:
        self.conn = mavutil.mavlink_connection(device, source_system=sysid, source_component=compid)
        self.conn.mav = M.MAVLink(self.conn, srcSystem=sysid, srcComponent=compid)
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.lock = threading.Lock()
        self.heartbeats = threading.Event()
        self.heartbeats.set()
        self._paused = threading.Event()
        self.last_heartbeat = 0.0
        self.history: list = []
        self.cursor = 0
        self._cv = threading.Condition()
        self._closed = threading.Event()
        self._threads = [threading.Thread(target=self._beat, daemon=True),
                         threading.Thread(target=self._read, daemon=True)]
        for t in self._threads:
            t.start()

    def _beat(self) -> None:
        while not self._closed.is_set():
            if self.heartbeats.is_set():
                with self.lock:
                    self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                    self.last_heartbeat = time.monotonic()
            else:
                self._paused.set()
            self._closed.wait(0.25)

    def pause_heartbeats(self) -> float:
        """Stop our heartbeat; returns the wall time of the last one sent."""
        self._paused.clear()
        self.heartbeats.clear()
        assert self._paused.wait(2.0)
        return self.last_heartbeat

    def _read(self) -> None:
        while not self._closed.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_type() != "BAD_DATA":
                with self._cv:
                    self.history.append(m)
                    self._cv.notify_all()

    def mark(self) -> int:
        with self._cv:
            self.cursor = len(self.history)
            return self.cursor

    def send(self, name: str, *args) -> None:
        self.mark()
        with self.lock:
            getattr(self.conn.mav, name + "_send")(*args)

    def recv(self, mtype, cond=lambda m: True, timeout: float = 3.0, since: int | None = None,
             advance: bool = True):
        """First match at/after ``since`` (default: the cursor); ``advance`` moves the cursor past it."""
        types = (mtype,) if isinstance(mtype, str) else tuple(mtype)
        i = self.cursor if since is None else since
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                while i < len(self.history):
                    m = self.history[i]
                    i += 1
                    if m.get_type() in types and cond(m):
                        if advance:
                            self.cursor = i
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)

    def command(self, command: int, *params: float, timeout: float = 3.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.send("command_long", 1, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", lambda m: m.command == command, timeout, advance=False)

    def target(self, x: float, y: float, mask: int = POSITION_ONLY_MASK, frame: int = M.MAV_FRAME_LOCAL_NED) -> None:
        self.send("set_position_target_local_ned", 0, 1, 1, frame, mask, x, y, 0, 0, 0, 0, 0, 0, 0, 0, 0)

    def close(self) -> None:
        self._closed.set()
        for t in self._threads:
            t.join(2)
        self.conn.close()


@pytest.fixture
def sitl_factory():
    made = []

    def make(seed=7, scenario=PAPER, params=(), lockstep=True):
        port = free_udp_port()
        truth: list[bytes] = []
        bearings: queue.Queue = queue.Queue()
        v = SitlVehicle(scenario, SitlConfig(seed=seed, lockstep=lockstep, udp=(f"udpin:127.0.0.1:{port}",),
                                             params=tuple(params)))
        v.add_truth_sink(truth.append)
        v.add_bearing_sink(bearings.put)
        v.start()
        gcs = Gcs(f"udpout:127.0.0.1:{port}")
        made.append((v, gcs))
        # the rover answers as soon as it has heard us (telemetry at 10 Hz, heartbeat at 1 Hz)
        assert gcs.recv(("HEARTBEAT", "ATTITUDE"), lambda m: m.get_srcSystem() == 1, timeout=5, since=0) is not None
        return v, gcs, truth, bearings

    yield make
    for v, gcs in made:
        gcs.close()
        v.stop()


def guided_armed(gcs: Gcs) -> None:
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    ack = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED


def test_pymavlink_client_full_session(sitl_factory):
    v, gcs, truth, bearings = sitl_factory()
    hb = gcs.recv("HEARTBEAT", lambda m: m.get_srcSystem() == 1)
    assert hb.type == M.MAV_TYPE_GROUND_ROVER and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED

    # every parameter once, count and index consistent
    gcs.send("param_request_list", 1, 1)
    seen = {}
    while True:
        m = gcs.recv("PARAM_VALUE", timeout=2)
        assert m is not None, f"parameter download stalled after {len(seen)}"
        seen[m.param_index] = m
        if len(seen) == m.param_count:
            break
    count = len(default_params(PAPER, 1))
    assert sorted(seen) == list(range(count))
    assert {m.param_count for m in seen.values()} == {count}
    names = {m.param_id: m for m in seen.values()}
    for name in ("FS_GCS_ENABLE", "FS_TIMEOUT", "FS_ACTION", "WP_SPEED", "SIM_BRG_ERR", "SIM_HDG_ERR"):
        assert name in names
    assert names["FS_TIMEOUT"].param_type == M.MAV_PARAM_TYPE_REAL32
    assert names["SIM_BRG_ERR"].param_value == pytest.approx(10.0)

    guided_armed(gcs)
    hb = gcs.recv("HEARTBEAT", lambda m: m.custom_mode == GUIDED and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None and hb.system_status == M.MAV_STATE_ACTIVE
    # arming takes the first look: a bearing at the start pose, before any move
    first = bearings.get(timeout=2)
    assert first.seq == 0 and first.time == 0.0

    targets = [(0.01, 0.0), (0.01, 0.01), (0.02, 0.015)]
    for i, (x, y) in enumerate(targets, start=1):
        gcs.target(x, y)
        pos = gcs.recv("LOCAL_POSITION_NED", lambda m: math.hypot(m.x - x, m.y - y) < 1e-6, timeout=3)
        assert pos is not None, f"never converged to target {i}"
        b = bearings.get(timeout=2)
        # the bearing carries the pose's timestamp (sim time), after that pose was reported
        assert b.time == pytest.approx(pos.time_boot_ms / 1000.0, abs=1e-9)
        assert b.seq == i
    # the truth is not what the odometry believes (1 % / 0.1 deg bounded noise)
    arrivals = [json.loads(t) for t in truth if b'"arrival"' in t]
    assert len(arrivals) == 3
    last = arrivals[-1]
    assert last["believed"][:2] == pytest.approx(list(targets[-1]), abs=1e-6)
    assert (last["x"], last["y"]) != pytest.approx(targets[-1], abs=1e-9)
    assert math.dist((last["x"], last["y"]), targets[-1]) < 0.02 * 0.03
    # bearing error within the scenario's bound
    for a in arrivals:
        err = (a["bearing"]["measured"] - a["bearing"]["true"] + math.pi) % (2 * math.pi) - math.pi
        assert abs(err) <= math.radians(10.0) + 1e-12

    ack = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    hb = gcs.recv("HEARTBEAT", lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    # Rover's vehicle_system_status: ACTIVE, armed or not, but in HOLD (STANDBY)
    assert hb is not None and hb.system_status == M.MAV_STATE_ACTIVE
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    hb = gcs.recv("HEARTBEAT", lambda m: m.custom_mode == HOLD)
    assert hb is not None and hb.system_status == M.MAV_STATE_STANDBY


def test_unknown_command_is_unsupported_and_known_ones_ack(sitl_factory):
    v, gcs, *_ = sitl_factory()
    ack = gcs.command(31337)
    assert ack is not None and ack.result == M.MAV_RESULT_UNSUPPORTED
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99)
    assert ack.result == M.MAV_RESULT_FAILED
    assert gcs.recv("STATUSTEXT", lambda m: "No such mode" in m.text) is not None
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 10)  # AUTO without mission
    assert ack.result == M.MAV_RESULT_FAILED
    ack = gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    ver = gcs.recv("AUTOPILOT_VERSION")
    assert ver is not None and ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert ver.flight_sw_version >> 24 == 4
    # SET_MESSAGE_INTERVAL: ATTITUDE off, then it stops arriving
    ack = gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    after_ack = gcs.mark()
    assert gcs.recv("ATTITUDE", timeout=1.0, since=after_ack) is None
    ack = gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 50_000)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert gcs.recv("ATTITUDE", timeout=1.0) is not None
    # legacy SET_MODE message switches mode too (no ack message exists for it)
    gcs.send("set_mode", 1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
    assert gcs.recv("HEARTBEAT", lambda m: m.custom_mode == HOLD) is not None


def test_parameters_set_read_and_refuse(sitl_factory):
    v, gcs, *_ = sitl_factory()
    index = v.rover.params.index("FS_TIMEOUT")
    gcs.send("param_set", 1, 1, b"FS_TIMEOUT", 2.5, M.MAV_PARAM_TYPE_REAL32)
    m = gcs.recv("PARAM_VALUE", lambda m: m.param_id == "FS_TIMEOUT")
    # a set's answer carries param_index -1 (GCS::send_parameter_value), 65535 on the wire
    assert m.param_value == pytest.approx(2.5) and m.param_index == 65535
    gcs.send("param_request_read", 1, 1, b"", index)
    m = gcs.recv("PARAM_VALUE", lambda m: m.param_id == "FS_TIMEOUT")
    assert m.param_value == pytest.approx(2.5) and m.param_index == index
    gcs.send("param_request_read", 1, 1, b"FS_TIMEOUT", -1)   # by name: the index asked, -1
    assert gcs.recv("PARAM_VALUE", lambda m: m.param_id == "FS_TIMEOUT").param_index == 65535
    # out of the SITL's range: refused with the unchanged value
    gcs.send("param_set", 1, 1, b"FS_ACTION", 42.0, M.MAV_PARAM_TYPE_INT8)
    m = gcs.recv("PARAM_VALUE", lambda m: m.param_id == "FS_ACTION")
    assert m.param_value == 2.0 and m.param_type == M.MAV_PARAM_TYPE_INT8
    assert gcs.recv("STATUSTEXT", lambda m: "Param write denied (FS_ACTION)" in m.text, since=0) is not None
    # no such name, or no finite value: no answer at all, as GCS_MAVLINK::handle_param_set and
    # param_io_timer (AP_Param::find fails: return); the read after it is answered, so it was taken
    start = gcs.mark()
    with gcs.lock:
        gcs.conn.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)
        gcs.conn.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
        gcs.conn.mav.param_set_send(1, 1, b"FS_TIMEOUT", float("nan"), M.MAV_PARAM_TYPE_REAL32)
        gcs.conn.mav.param_request_read_send(1, 1, b"", index)
    m = gcs.recv("PARAM_VALUE", lambda m: m.param_id == "FS_TIMEOUT", since=start)
    assert m is not None and m.param_value == pytest.approx(2.5)
    assert gcs.recv(("PARAM_VALUE", "STATUSTEXT"), lambda m: getattr(m, "param_id", "") == "NO_SUCH_PARAM"
                    or "PARAM" in getattr(m, "text", ""), timeout=0.5, since=start) is None


def test_parameters_answer_the_asking_link_and_a_set_every_link():
    """Two stations on two links of the rover (two ArduPilot channels): a read or the list
    is answered on the asking link only (GCS_Param.cpp: the reply's ``chan``), a set's new
    value goes to every link (GCS::send_parameter_value: all active channels)."""
    ports = [free_udp_port(), free_udp_port()]
    v = SitlVehicle(PAPER, SitlConfig(seed=7, udp=tuple(f"udpin:127.0.0.1:{p}" for p in ports)))
    v.start()
    a, b = Gcs(f"udpout:127.0.0.1:{ports[0]}"), Gcs(f"udpout:127.0.0.1:{ports[1]}", sysid=254)
    try:
        for gcs in (a, b):
            assert gcs.recv("HEARTBEAT", lambda m: m.get_srcSystem() == 1, timeout=5, since=0) is not None
        index = v.rover.params.index("FS_ACTION")
        b.mark()
        a.send("param_request_read", 1, 1, b"FS_ACTION", -1)
        assert a.recv("PARAM_VALUE", lambda m: m.param_id == "FS_ACTION") is not None
        a.send("param_request_list", 1, 1)
        assert a.recv("PARAM_VALUE", lambda m: m.param_index == len(v.rover.params) - 1) is not None
        # b's own read, sent after a's were answered, is the first PARAM_VALUE b hears
        mark_b = b.cursor
        b.send("param_request_read", 1, 1, b"", index)
        first = b.recv("PARAM_VALUE", since=mark_b)
        assert first is not None and first.param_id == "FS_ACTION" and first.param_index == index
        # a set from b: its new value on both links
        a.mark()
        b.send("param_set", 1, 1, b"FS_ACTION", 1.0, M.MAV_PARAM_TYPE_INT8)
        for gcs in (a, b):
            m = gcs.recv("PARAM_VALUE", lambda m: m.param_id == "FS_ACTION")
            assert m is not None and m.param_value == 1.0
        assert v.rover.params["FS_ACTION"] == 1.0
    finally:
        a.close()
        b.close()
        v.stop()


def test_commands_and_the_mission_protocol_are_answered_on_the_asking_link_only():
    """Two stations on two links of the rover (two ArduPilot channels): a COMMAND_ACK
    (GCS_MAVLINK::handle_command_int: ``mavlink_msg_command_ack_send(chan, ...)``), an upload's
    requests, their re-send and its MISSION_ACK (MissionItemProtocol.cpp: the upload's ``link``)
    and a download's MISSION_COUNT (``_link.get_chan()``) go to the asking station's link only;
    the heartbeat and a mode change's effect reach both."""
    ports = [free_udp_port(), free_udp_port()]
    v = SitlVehicle(PAPER, SitlConfig(seed=7, udp=tuple(f"udpin:127.0.0.1:{p}" for p in ports)))
    v.start()
    a, b = Gcs(f"udpout:127.0.0.1:{ports[0]}"), Gcs(f"udpout:127.0.0.1:{ports[1]}", sysid=254)
    lat, lon = (int(round(d * 1e7)) for d in latlon(np.array([0.5, 0.2])))
    try:
        for gcs in (a, b):
            assert gcs.recv("HEARTBEAT", lambda m: m.get_srcSystem() == 1, timeout=5, since=0) is not None
        ack = a.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and ack.target_system == 255
        assert b.recv("HEARTBEAT", lambda m: m.custom_mode == HOLD, timeout=5) is not None   # its effect: everyone's
        # a's upload of two items, the first request left unanswered until it is sent again
        a.send("mission_count", 1, 1, 2, M.MAV_MISSION_TYPE_MISSION)
        first = a.recv("MISSION_REQUEST_INT", lambda m: m.seq == 0)
        assert first is not None and first.target_system == 255
        assert a.recv("MISSION_REQUEST_INT", lambda m: m.seq == 0, timeout=5) is not None, "no re-sent request"
        for seq in range(2):
            a.send("mission_item_int", 1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                   0, 0, 0, 0, lat, lon, 0, M.MAV_MISSION_TYPE_MISSION)
            if seq == 0:
                assert a.recv("MISSION_REQUEST_INT", lambda m: m.seq == 1) is not None
        done = a.recv("MISSION_ACK", since=0)
        assert done is not None and done.type == M.MAV_MISSION_ACCEPTED and done.target_system == 255
        # b's download and b's command: answered to b, after everything a was answered above
        b.send("mission_request_list", 1, 1, M.MAV_MISSION_TYPE_MISSION)
        count = b.recv("MISSION_COUNT")
        assert count is not None and count.count == 2 and count.target_system == 254
        ack = b.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack is not None and ack.target_system == 254 and b.recv("AUTOPILOT_VERSION") is not None
        # a link hears in the order the rover sent: nothing of the other station's came before
        answers = ("COMMAND_ACK", "MISSION_ACK", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_COUNT",
                   "MISSION_ITEM_INT", "AUTOPILOT_VERSION")
        heard_b = [m.get_type() for m in b.history if m.get_type() in answers]
        heard_a = [m.get_type() for m in a.history if m.get_type() in answers]
        assert heard_b == ["MISSION_COUNT", "COMMAND_ACK", "AUTOPILOT_VERSION"], heard_b
        assert "MISSION_COUNT" not in heard_a and heard_a.count("COMMAND_ACK") == 1, heard_a
    finally:
        a.close()
        b.close()
        v.stop()


def test_each_link_has_its_own_stream_rates():
    """Two stations on two links (two ArduPilot channels, each with its own stream rates):
    a's SET_MESSAGE_INTERVAL and b's REQUEST_DATA_STREAM change the asking link's rates only
    (GCS_MAVLINK::set_message_interval, handle_request_data_stream: of their ``chan``), read
    back per link with GET_MESSAGE_INTERVAL and seen in what each link receives; the SR0_
    parameter, every link's at boot, is not changed."""
    ports = [free_udp_port(), free_udp_port()]
    v = SitlVehicle(PAPER, SitlConfig(seed=7, udp=tuple(f"udpin:127.0.0.1:{p}" for p in ports)))
    v.start()
    a, b = Gcs(f"udpout:127.0.0.1:{ports[0]}"), Gcs(f"udpout:127.0.0.1:{ports[1]}", sysid=254)
    pos = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED

    def interval(gcs: Gcs, msg_id: int) -> int:
        gcs.send("command_long", 1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id, 0, 0, 0, 0, 0, 0)
        reply = gcs.recv("MESSAGE_INTERVAL", lambda m: m.message_id == msg_id)
        assert reply is not None
        return reply.interval_us

    try:
        for gcs in (a, b):
            assert gcs.recv("HEARTBEAT", lambda m: m.get_srcSystem() == 1, timeout=5, since=0) is not None
        assert interval(a, pos) == interval(b, pos) == 100_000   # SR0_POSITION 10 Hz, both links
        ack = a.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, pos, 1_000_000)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert interval(a, pos) == 1_000_000 and interval(b, pos) == 100_000
        # what each link receives: while b gets 10 positions, a gets at most 2 or 3
        start_a, start_b = a.mark(), b.mark()
        assert wait_until_count(b, "LOCAL_POSITION_NED", start_b, 10, timeout=10)
        got_a = sum(m.get_type() == "LOCAL_POSITION_NED" for m in a.history[start_a:])
        assert got_a <= 3, got_a
        # b's REQUEST_DATA_STREAM: b's position group at 2 Hz, a's as it was, the parameter as it was
        b.send("request_data_stream", 1, 1, M.MAV_DATA_STREAM_POSITION, 2, 1)
        assert wait_until(lambda: interval(b, pos) == 500_000, 5)
        assert interval(a, pos) == 1_000_000 and v.rover.params["SR0_POSITION"] == 10
        assert interval(b, M.MAVLINK_MSG_ID_ATTITUDE) == 100_000   # another group of b's: unchanged
    finally:
        a.close()
        b.close()
        v.stop()


def wait_until_count(gcs: Gcs, mtype: str, since: int, n: int, timeout: float) -> bool:
    """True once ``gcs`` has received ``n`` messages of ``mtype`` after history index ``since``."""
    deadline = time.monotonic() + timeout
    with gcs._cv:
        while sum(m.get_type() == mtype for m in gcs.history[since:]) < n:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            gcs._cv.wait(left)
    return True


def _no_motion(gcs: Gcs, v: SitlVehicle, reason: str) -> None:
    assert gcs.recv("STATUSTEXT", lambda m: reason in m.text) is not None
    s = v.state()
    assert not s.moving and s.believed[:2] == (0.0, 0.0) and s.true[:2] == (0.0, 0.0) and s.legs_completed == 0


def test_unsupported_type_mask_rejected_without_motion(sitl_factory):
    v, gcs, *_ = sitl_factory()
    guided_armed(gcs)
    gcs.target(0.5, 0.5, mask=0b110111000111)  # velocity only
    _no_motion(gcs, v, "type_mask")


def test_nan_target_rejected_without_motion(sitl_factory):
    v, gcs, *_ = sitl_factory()
    guided_armed(gcs)
    gcs.target(float("nan"), 0.5)
    _no_motion(gcs, v, "not finite")


@pytest.mark.parametrize("lockstep", [True, False])
def test_a_target_taken_disarmed_is_driven_once_armed(sitl_factory, lockstep):
    """Rover's GUIDED takes a destination while disarmed (ModeGuided::set_desired_location has
    no arming check; GCS_MAVLINK_Rover's target handlers check the mode only): the rover
    reports it, stays where it is with no velocity, and drives the whole leg once armed, its
    first look (the arming bearing) at the start."""
    v, gcs, _truth, bearings = sitl_factory(lockstep=lockstep)
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    gcs.target(0.01, 0.0)
    report = gcs.recv("POSITION_TARGET_GLOBAL_INT", timeout=5)
    assert report is not None
    assert (report.lat_int, report.lon_int) == tuple(round(d * 1e7) for d in latlon(np.array([0.01, 0.0])))
    pos = gcs.recv("LOCAL_POSITION_NED", timeout=3)
    time.sleep(0.3)   # what a disarmed rover may do meanwhile: nothing (the check below)
    pos = gcs.recv("LOCAL_POSITION_NED", timeout=3)
    assert pos is not None and (pos.x, pos.y, pos.vx, pos.vy) == (0.0, 0.0, 0.0, 0.0)
    s = v.state()
    assert not s.moving and s.believed[:2] == (0.0, 0.0) and s.legs_completed == 0
    assert gcs.recv("STATUSTEXT", lambda m: "disarmed" in m.text, timeout=0.5, since=0) is None
    ack = gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    first_look = bearings.get(timeout=5)
    assert gcs.recv("MISSION_ITEM_REACHED", lambda m: m.seq == 0, timeout=10) is not None
    s = v.state()
    assert s.legs_completed == 1 and s.believed[:2] == pytest.approx((0.01, 0.0), abs=1e-6)
    # the whole leg was driven after the arming: 1 cm at CRUISE_SPEED 0.1 m/s is 0.1 s of its clock
    arrival = gcs.recv("LOCAL_POSITION_NED", lambda m: abs(m.x - 0.01) < 1e-6, since=0)
    assert arrival is not None and arrival.time_boot_ms - round(first_look.time * 1000) >= 100


def test_gcs_failsafe_holds_within_timeout(sitl_factory):
    v, gcs, *_ = sitl_factory(params=(("FS_GCS_ENABLE", 1), ("FS_TIMEOUT", 1.0)))
    guided_armed(gcs)
    assert gcs.recv("HEARTBEAT", lambda m: m.custom_mode == GUIDED) is not None
    silent_since = gcs.pause_heartbeats()
    hb = gcs.recv("HEARTBEAT", lambda m: m.custom_mode == HOLD, timeout=1.0 + 1.0 + 0.5)
    assert hb is not None, "no HOLD after GCS silence"
    assert time.monotonic() - silent_since <= 1.0 + 1.0
    assert hb.system_status == M.MAV_STATE_CRITICAL
    assert v.state().mode == HOLD
    # heartbeat back: failsafe clears, mode stays HOLD (as Rover)
    gcs.heartbeats.set()
    assert gcs.recv("STATUSTEXT", lambda m: "Failsafe Cleared" in m.text) is not None
    assert v.state().mode == HOLD and not v.state().failsafe


def _drive(seed: int, sitl_factory) -> list[bytes]:
    v, gcs, truth, bearings = sitl_factory(seed=seed)
    guided_armed(gcs)
    bearings.get(timeout=3)   # the arming bearing, at the start pose
    for k in range(5):
        gcs.target(0.01 * (k + 1), 0.003 * k)
        bearings.get(timeout=3)
    v.stop()
    return list(truth)


def test_lockstep_is_deterministic_for_a_seed(sitl_factory):
    a = _drive(11, sitl_factory)
    b = _drive(11, sitl_factory)
    c = _drive(12, sitl_factory)
    assert len(a) == 7 and a == b   # start, armed, 5 arrivals
    assert a != c
    times = [json.loads(t)["time"] for t in a]
    # simulated time only: strictly increasing, whole 20 ms ticks, about 0.1 s per 1 cm step
    assert times[0] == times[1] == 0.0   # start and the arming look: no time passes idle
    assert all(t1 > t0 for t0, t1 in zip(times[1:], times[2:]))
    assert all(abs(t / 0.02 - round(t / 0.02)) < 1e-9 for t in times)
    assert times[-1] == pytest.approx(0.58)


# --- the core without sockets -----------------------------------------------------------


class Recorder:
    def __init__(self) -> None:
        self.msgs = []

    def send(self, msg) -> None:
        self.msgs.append(msg)

    def of(self, mtype):
        return [m for m in self.msgs if m.get_type() == mtype]


def _gcs_msg(builder: str, *args):
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = getattr(mav, builder + "_encode")(*args)
    # through the real codec: pack, parse back
    buf = msg.pack(mav)
    return M.MAVLink(None).decode(bytearray(buf))


class Packing(Recorder):
    """A transport that packs every message with pymavlink's codec (as the links do) and keeps it parsed back."""

    def __init__(self) -> None:
        super().__init__()
        self.mav = M.MAVLink(None, srcSystem=1, srcComponent=1)

    def send(self, msg) -> None:
        self.msgs.append(M.MAVLink(None).decode(bytearray(msg.pack(self.mav))))


def test_core_a_speed_past_the_integer_velocity_fields_is_reported_saturated():
    """A valid 10 km step, driven at the default CRUISE_SPEED (a step in 0.1 s): 100 km/s
    does not fit GLOBAL_POSITION_INT's int16 cm/s nor GPS_RAW_INT's uint16; packing it
    raised struct.error and ended the SITL's loop. The fields saturate instead."""
    rover = Rover(replace(PAPER, name="km", step=10000.0, source=(0.0, 20000.0)), seed=1,
                  params={"SR0_POSITION": 50, "SR0_EXT_STAT": 50})
    rec = Packing()
    rover.transports.append(rec)
    rover.start(0.0)
    rover.set_mode(GUIDED)
    rover.arm(True)
    rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580,
                          10000.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0.0)
    wall = 0.0
    while rover.busy:
        rover.advance(20_000, wall)
        wall += 0.02
        rover.service(wall)
    moving = [m for m in rec.of("GLOBAL_POSITION_INT") if m.vx]
    assert moving and all(m.vx == 2**15 - 1 and m.vy == 0 for m in moving)     # north at the field's end
    assert rover.belief[0] == pytest.approx(10000.0, rel=0.02)
    rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580,
                          rover.belief[0], -10000.0, 0, 0, 0, 0, 0, 0, 0, 0, 0), wall)
    while rover.busy:
        rover.advance(20_000, wall)
        wall += 0.02
        rover.service(wall)
    west = [m for m in rec.of("GLOBAL_POSITION_INT") if m.vy < 0]
    assert west and all(m.vy == -(2**15) for m in west)
    gps = [m.vel for m in rec.of("GPS_RAW_INT") if m.vel]
    assert gps and set(gps) == {2**16 - 2}          # UINT16_MAX would say "unknown"


def test_core_body_frame_stationary_bearings_and_offsets():
    rover = Rover(PRESETS["paper-2016-body"], seed=3, params={"SIM_BRG_RATE": 10.0})
    rec = Recorder()
    rover.transports.append(rec)
    readings = []
    rover.bearing_sinks.append(readings.append)
    rover.start(0.0)
    rover.handle(_gcs_msg("command_long", 1, 1, 176, 0, 1, GUIDED, 0, 0, 0, 0, 0), 0.0)
    rover.handle(_gcs_msg("command_long", 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), 0.0)
    # body offset: 1 cm forward when heading is 0 -> north
    rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, M.MAV_FRAME_BODY_OFFSET_NED, 3576,
                          0.0, 0.01, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0.0)
    assert rover.busy
    while rover.busy:
        rover.advance(20_000, 0.0)
    assert rover.belief == pytest.approx([0.0, 0.01], abs=1e-9)
    assert rover.belief_heading == pytest.approx(math.pi / 2)
    arrival = readings[-1]
    assert arrival.frame == "body" and arrival.time == pytest.approx(0.1)
    # body bearing of the source (0, 1) from about (0, 0.01) heading east: about 0
    assert abs(arrival.true_azimuth) < math.radians(0.2)
    # stationary: bearings at SIM_BRG_RATE on the wall clock
    n = len(readings)
    for wall in (0.05, 0.2, 0.31, 0.42):
        rover.service(wall)
    assert len(readings) >= n + 2
    assert {r.seq for r in readings} == set(range(len(readings)))


def test_core_rejects_bad_construction_and_params():
    with pytest.raises(InputError):
        Rover(PAPER, vehicle=0)
    with pytest.raises(ConfigError):
        Rover(PAPER, params={"FS_ACTION": 9})
    rover = Rover(PAPER)
    with pytest.raises(InputError):
        rover.params.set("FS_TIMEOUT", float("nan"))
    assert rover.params["FS_TIMEOUT"] == 1.5
    with pytest.raises(InputError):
        rover.advance(-1, 0.0)


def test_core_disarm_mid_leg_stops_and_rtl_returns_home():
    rover = Rover(PAPER, seed=5)
    rover.transports.append(Recorder())
    rover.set_mode(GUIDED)
    rover.arm(True)
    rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580,
                          0.1, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0.0)
    rover.advance(200_000, 0.0)  # 0.2 s of a 1 s leg
    assert 0.0 < rover.belief[0] < 0.1
    rover.arm(False)
    assert not rover.busy and rover.legs_completed == 0
    mid = rover.belief.copy()
    rover.advance(1_000_000, 0.0)
    assert np.array_equal(rover.belief, mid)
    rover.arm(True)
    assert rover.set_mode(11)  # RTL
    while rover.busy:
        rover.advance(20_000, 0.0)
    assert rover.belief == pytest.approx([0.0, 0.0], abs=1e-12)


def test_core_reboot_restarts_the_boot_clock_disarmed_in_initial_mode_where_it_stood():
    rover = Rover(PAPER, seed=5)
    rec = Recorder()
    rover.transports.append(rec)
    truth = []
    rover.truth_sinks.append(truth.append)
    rover.start(0.0)
    rover.set_mode(GUIDED)
    rover.arm(True)
    rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580,
                          0.1, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0.0)
    rover.advance(3_000_000, 0.0)
    rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580,
                          0.2, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0.0)
    rover.advance(200_000, 0.0)   # mid-leg
    before_ms, where = rover.time_ms, rover.belief.copy()
    assert before_ms >= 3000 and rover.busy
    rover.handle(_gcs_msg("command_long", 1, 1, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 0, 0, 0, 0, 0, 0, 0), 0.0)
    assert rec.of("COMMAND_ACK")[-1].result == M.MAV_RESULT_UNSUPPORTED and rover.reboots == 0   # param1 0: nothing
    rover.handle(_gcs_msg("command_long", 1, 1, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 0, 0), 0.0)
    ack = rec.of("COMMAND_ACK")[-1]
    assert ack.command == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and ack.result == M.MAV_RESULT_ACCEPTED
    assert rover.reboots == 1 and not rover.armed and not rover.busy
    assert rover.mode == int(rover.params["INITIAL_MODE"])
    assert rover.time_ms == 0 and np.array_equal(rover.belief, where)
    rover.advance(500_000, 0.0)
    sent = len(rec.msgs)
    rover.handle(_gcs_msg("command_long", 1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0), 0.6)
    rover.service(0.6)
    assert len(rec.msgs) == sent        # booting: silent, and deaf to the request
    rover.service(BOOT_SECONDS + 0.1)   # booted: its banner, heartbeat and telemetry
    assert [m.get_type() for m in rec.msgs[sent:]].count("HEARTBEAT") == 1
    assert not [a for a in rec.of("COMMAND_ACK") if a.command == M.MAV_CMD_REQUEST_MESSAGE]
    pos = rec.of("LOCAL_POSITION_NED")[-1]
    assert pos.time_boot_ms <= 500 < before_ms                  # the clock went back
    assert (pos.x, pos.y) == pytest.approx((where[0], where[1]), abs=1e-6)   # the same frame
    assert json.loads(truth[-2])["event"] == "reboot"
    assert rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580,
                                 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0.6) is None and not rover.busy   # disarmed


def test_cli_sim_runs_and_answers(tmp_path):
    from robustloc.cli import main

    port = free_udp_port()
    rc = []
    t = threading.Thread(target=lambda: rc.append(main(["sim", "--no-zenoh", "--udp", f"udpin:127.0.0.1:{port}",
                                                        "--duration", "1.5", "--seed", "3",
                                                        "--param", "FS_TIMEOUT=3"])))
    t.start()
    gcs = Gcs(f"udpout:127.0.0.1:{port}")
    try:
        assert gcs.recv("HEARTBEAT", lambda m: m.get_srcSystem() == 1, timeout=5, since=0) is not None
        gcs.send("param_request_read", 1, 1, b"FS_TIMEOUT", -1)
        assert gcs.recv("PARAM_VALUE", lambda m: m.param_id == "FS_TIMEOUT").param_value == 3.0
    finally:
        t.join(10)
        gcs.close()
    assert rc == [0]
    assert main(["sim", "--no-zenoh"]) == 1  # no transport at all: one-line error, exit 1


def test_realtime_clock_follows_the_wall(sitl_factory):
    v, gcs, truth, bearings = sitl_factory(lockstep=False)
    guided_armed(gcs)
    bearings.get(timeout=3)   # the arming look
    t0 = time.monotonic()
    first = gcs.recv("LOCAL_POSITION_NED")
    gcs.target(0.05, 0.0)  # 0.5 s at the default 0.1 m/s
    pos = gcs.recv("LOCAL_POSITION_NED", lambda m: abs(m.x - 0.05) < 1e-6, timeout=3)
    elapsed = time.monotonic() - t0
    assert pos is not None and elapsed >= 0.45
    assert (pos.time_boot_ms - first.time_boot_ms) / 1000.0 == pytest.approx(elapsed, abs=0.25)
    assert bearings.get(timeout=1).time == pytest.approx(pos.time_boot_ms / 1000.0)


def test_tcp_transport_and_sink_failures_do_not_stop_the_rover():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    v = SitlVehicle(PAPER, SitlConfig(seed=1, udp=(f"tcpin:127.0.0.1:{port}",)))
    good: queue.Queue = queue.Queue()

    def broken(reading):
        raise RuntimeError("subscriber went away")

    v.add_bearing_sink(broken)
    v.add_bearing_sink(good.put)
    with v:
        gcs = Gcs(f"tcp:127.0.0.1:{port}")
        try:
            assert gcs.recv(("HEARTBEAT", "ATTITUDE"), lambda m: m.get_srcSystem() == 1, timeout=5, since=0)
            guided_armed(gcs)
            assert good.get(timeout=3).seq == 0   # the arming look
            gcs.target(0.0, 0.01)
            assert good.get(timeout=3).seq == 1
            assert gcs.recv("MISSION_ITEM_REACHED", lambda m: m.seq == 0) is not None
            assert v.rover.sink_errors == 2 and v.state().legs_completed == 1
        finally:
            gcs.close()

_floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.sampled_from([0.0, 1.0, 15.0]))


@settings(max_examples=150, deadline=None)
@given(command=st.one_of(st.integers(0, 65535), st.sampled_from([176, 400, 511, 512, 520, 178, 20, 510])),
       params=st.lists(_floats, min_size=7, max_size=7))
def test_every_command_long_is_acked_and_never_breaks_the_rover(command, params):
    rover = Rover(PAPER, seed=0)
    rec = Recorder()
    rover.transports.append(rec)
    rover.handle(_gcs_msg("command_long", 1, 1, command, 0, *params), 0.0)
    acks = rec.of("COMMAND_ACK")
    assert len(acks) == 1 and acks[0].command == command
    assert acks[0].result in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_FAILED, M.MAV_RESULT_UNSUPPORTED,
                              M.MAV_RESULT_DENIED, M.MAV_RESULT_COMMAND_INT_ONLY)
    assert np.all(np.isfinite(rover.belief)) and not rover.busy


def test_the_destination_is_reported_as_rover_does_only_while_the_mode_has_one(sitl_factory):
    """POSITION_TARGET_GLOBAL_INT (extended-status stream): none in GUIDED before a target
    (Rover enters GUIDED stopped), the target about the EKF origin once given, none in HOLD,
    home in RTL; bridges.autopilot reads it back to the same point."""
    from robustloc.bridges import autopilot
    from robustloc.bridges.geodesy import geodetic_to_local

    v, gcs, *_ = sitl_factory(params=(("SR0_EXT_STAT", 10),), lockstep=False)
    reported = lambda m: m.get_srcSystem() == 1   # noqa: E731
    guided_armed(gcs)
    gcs.mark()
    assert gcs.recv("SYS_STATUS", reported, timeout=3) is not None   # the stream runs ...
    assert gcs.recv("POSITION_TARGET_GLOBAL_INT", reported, timeout=1.0) is None   # ... with no destination
    gcs.target(0.3, -0.2)
    report = gcs.recv("POSITION_TARGET_GLOBAL_INT", reported, timeout=3)
    assert report is not None and report.coordinate_frame == M.MAV_FRAME_GLOBAL
    rt = autopilot.decode(report)
    assert isinstance(rt, autopilot.ReportedTarget) and rt.geodetic
    x, y = geodetic_to_local(rt.a, rt.b, v.rover.origin[0], v.rover.origin[1])
    assert math.hypot(x - 0.3, y + 0.2) < 0.012   # degE7 rounding: 1.1 cm at most
    ack = gcs.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    gcs.mark()
    assert gcs.recv("SYS_STATUS", reported, timeout=3) is not None
    assert gcs.recv("POSITION_TARGET_GLOBAL_INT", reported, timeout=1.0) is None
    ack = gcs.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    home = gcs.recv("POSITION_TARGET_GLOBAL_INT", reported, timeout=3)
    hx, hy = geodetic_to_local(home.lat_int * 1e-7, home.lon_int * 1e-7, v.rover.origin[0], v.rover.origin[1])
    assert math.hypot(hx - v.rover.home[0], hy - v.rover.home[1]) < 0.012


def test_core_change_speed_is_taken_as_rovers_modes_take_it():
    """MAV_CMD_DO_CHANGE_SPEED as Rover answers it (GCS_MAVLINK_Rover, Mode::set_desired_speed,
    AR_WPNav::set_speed_max): DENIED for a climb or descent speed; FAILED in a mode without a
    destination (MANUAL, HOLD; GUIDED before its first one, the stopped submode it enters
    with) and below 0.05 m/s (0 too); ACCEPTED above the cruise speed, and the next leg runs
    at it; a mode change drops it."""
    rover = Rover(PAPER, seed=1)
    rec = Recorder()
    rover.transports.append(rec)
    rover.start(0.0)

    def speed(value: float, kind: float = 1.0) -> int:
        rover.handle(_gcs_msg("command_long", 1, 1, M.MAV_CMD_DO_CHANGE_SPEED, 0, kind, value, -1, 0, 0, 0, 0), 0.0)
        return [a for a in rec.of("COMMAND_ACK") if a.command == M.MAV_CMD_DO_CHANGE_SPEED][-1].result

    cruise = rover.params["CRUISE_SPEED"]
    assert speed(0.5) == M.MAV_RESULT_FAILED                 # MANUAL
    rover.set_mode(HOLD)
    assert speed(0.5) == M.MAV_RESULT_FAILED
    assert rover.set_mode(GUIDED) and rover.arm(True)
    assert speed(0.5) == M.MAV_RESULT_FAILED                 # GUIDED with no destination yet
    rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580,
                          0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0.0)   # where it stands: a destination
    assert speed(0.5, kind=2.0) == M.MAV_RESULT_DENIED       # a climb speed
    assert speed(0.0) == M.MAV_RESULT_FAILED and speed(0.04) == M.MAV_RESULT_FAILED
    assert speed(float("nan")) == M.MAV_RESULT_FAILED and rover.speed_override is None
    assert speed(3 * cruise) == M.MAV_RESULT_ACCEPTED and rover.speed_override == pytest.approx(3 * cruise)
    rover.handle(_gcs_msg("set_position_target_local_ned", 0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580,
                          0.03, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0), 0.0)
    assert rover.leg.duration_us == pytest.approx(1e6 * 0.03 / (3 * cruise), rel=0.05)
    assert rover.set_mode(HOLD) and rover.speed_override is None


def test_core_heartbeat_system_status_is_rovers():
    """HEARTBEAT.system_status as Rover's vehicle_system_status: ACTIVE armed or not, STANDBY
    in HOLD, CRITICAL while its GCS failsafe is on."""
    rover = Rover(PAPER, seed=1, params={"FS_GCS_ENABLE": 1, "FS_TIMEOUT": 1.0})
    rec = Recorder()
    rover.transports.append(rec)
    rover.start(0.0)
    status = lambda: rec.of("HEARTBEAT")[-1].system_status   # noqa: E731
    rover.set_mode(GUIDED)
    rover.service(0.0)   # a mode change's heartbeat goes at the next service
    assert status() == M.MAV_STATE_ACTIVE
    rover.arm(True)
    assert status() == M.MAV_STATE_ACTIVE
    rover.set_mode(HOLD)
    rover.service(0.0)
    assert status() == M.MAV_STATE_STANDBY
    rover.set_mode(GUIDED)
    rover.handle(_gcs_msg("heartbeat", M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0), 0.0)
    rover.service(5.0)    # no heartbeat of its GCS for 5 s: the failsafe's HOLD
    assert rover.failsafe_triggered and rover.mode == HOLD
    assert status() == M.MAV_STATE_CRITICAL


def test_two_mode_changes_handled_together_show_in_one_heartbeat_the_second_as_rovers_pushed_heartbeat():
    """Rover::set_mode pushes MSG_HEARTBEAT (one bit per channel, sent by the next
    update_send): GUIDED, then MANUAL and GUIDED again in one received batch, gives one
    heartbeat and it says GUIDED; MANUAL is never on the wire. Entering GUIDED again stops the
    rover with no destination (ModeGuided::_enter: start_stop), so none is reported; a single
    change's heartbeat goes at once, at the next service, before the next is due."""
    rover = Rover(PAPER, seed=1)
    rec = Recorder()
    rover.transports.append(rec)
    rover.start(0.0)
    assert rover.set_mode(GUIDED) and rover.arm(True)
    rover.service(0.0)
    assert rover.next_wall_deadline(0.0) > 0.0   # nothing pushed is left
    assert rover._guided_goto(np.array([0.5, 0.5]), 0.0) and rover.destination() is not None
    sent = len(rec.msgs)
    for mode in (MANUAL, GUIDED):
        rover.handle(_gcs_msg("command_long", 1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                              mode, 0, 0, 0, 0, 0), 0.01)
    assert [m.get_type() for m in rec.msgs[sent:]].count("HEARTBEAT") == 0   # pushed, not yet sent
    assert rover.next_wall_deadline(0.01) == 0.01   # due now
    rover.service(0.01)
    beats = [m for m in rec.msgs[sent:] if m.get_type() == "HEARTBEAT"]
    assert [b.custom_mode for b in beats] == [GUIDED]
    assert rover.destination() is None and not rover.busy   # stopped, nothing to report
    assert rover._build("POSITION_TARGET_GLOBAL_INT") is None


def test_the_set_mode_message_is_acked_as_command_11_as_ardupilot_does():
    """GCS_Common.cpp handle_set_mode: a COMMAND_ACK with ``command`` = 11 (the message's id)
    to the asker: ACCEPTED, FAILED for a mode refused, DENIED without the custom-mode flag
    (the mode unchanged). The SITL answered nothing."""
    rover = Rover(PAPER, seed=1)
    rec = Recorder()
    rover.transports.append(rec)
    rover.start(0.0)

    def set_mode(base_mode, mode):
        rover.handle(_gcs_msg("set_mode", 1, base_mode, mode), 0.1)
        ack = rec.of("COMMAND_ACK")[-1]
        assert (ack.command, ack.target_system) == (M.MAVLINK_MSG_ID_SET_MODE, 255), ack
        return ack.result

    assert set_mode(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD) == M.MAV_RESULT_ACCEPTED and rover.mode == HOLD
    assert set_mode(0, GUIDED) == M.MAV_RESULT_DENIED and rover.mode == HOLD
    assert set_mode(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99) == M.MAV_RESULT_FAILED and rover.mode == HOLD
