"""Bad MAVLink on the SITL's ``mavlink/in`` key (vehicle side).

Random bytes, truncated frames, bad CRC, valid frames from an unexpected system id
(SYSID_ENFORCE=1, as ArduPilot's GCS_MAVLINK::accept_packet), COMMAND_LONG with
out-of-range parameters, SET_POSITION_TARGET_LOCAL_NED with NaN/Inf/huge coordinates,
unsupported masks or frames, SET_MODE to modes that do not exist: the rover never moves
(truth and belief unchanged, no leg started), its mode, arming and speed stay, every
command is answered with a non-ACCEPTED COMMAND_ACK; after each batch a valid target
moves it. >= 10 000 inputs in CI through the link's real parser, plus a run over Zenoh
against a running SitlVehicle.
"""

from __future__ import annotations

import math

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import open_zenoh_pair, wait_until
from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink, new_mavlink
from robustloc.sim.protocol import Rover
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

from test_fuzz_service import BATCH, CI_INPUTS, TALLY

PAPER = load_scenario("paper-2016")
GCS = 255
SUPPORTED_FRAMES = (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                    M.MAV_FRAME_BODY_OFFSET_NED)
MUST_IGNORE = 8 | 16 | 32 | 64 | 128 | 256 | 1024 | 2048
ALLOWED_MODES = (0, 1, 3, 4, 5, 11, 12, 15)   # modes the SITL would enter (some of them move it)
LINK_REJECTS = ("bad_crc", "truncated", "garbage", "unknown_id", "bad_signature", "unsigned_rejected")


class Collector:
    def __init__(self) -> None:
        self.msgs: list = []

    def send(self, msg) -> None:
        self.msgs.append(msg)


def rover_fingerprint(r: Rover) -> tuple:
    return (tuple(r.true_pos), tuple(r.belief), r.true_heading, r.belief_heading, r.mode, r.armed, r.leg is None,
            r.legs_started, r.legs_completed, r.speed_override, r.time_us, tuple(r.velocity))


finite = st.floats(-100, 100, allow_nan=False, width=32)
bad_coord = st.one_of(st.sampled_from((math.nan, math.inf, -math.inf)), st.floats(1.0001e7, 3e38),
                      st.floats(-3e38, -1.0001e7))
not_01 = st.one_of(st.sampled_from((math.nan, math.inf, -math.inf)),
                   st.floats(allow_nan=False, width=32).filter(lambda v: v not in (0.0, 1.0)))
bad_mode = st.one_of(st.sampled_from((math.nan, math.inf, -math.inf, 1e30, -1.0, 2.0, 13.0, 14.0, 10.0, 16.0)),
                     st.integers(17, 10**6).map(float))
bad_speed = st.one_of(st.sampled_from((math.nan, math.inf, -math.inf, 0.0)), st.floats(-3e38, 0.0),  # below 0.05: Rover
                      st.floats(0.0, 0.0499))
bad_mask = st.integers(0, 65535).filter(lambda m: m & 3 or (m & MUST_IGNORE) != MUST_IGNORE)

sitl_spec = st.one_of(
    st.tuples(st.just("bytes"), st.binary(min_size=1, max_size=600)),
    st.tuples(st.just("truncated"), st.floats(0, 0.999)),
    st.tuples(st.just("bad_crc"), st.integers(1, 10_000), st.integers(1, 255)),
    st.tuples(st.just("wrong_system"), st.integers(1, 254), st.sampled_from(("target", "rtl", "mode"))),
    st.tuples(st.just("arm"), not_01),
    st.tuples(st.just("set_mode_cmd"), st.floats(1, 1), bad_mode),
    st.tuples(st.just("set_mode_cmd_noflag"), st.sampled_from((0.0, 2.0, 128.0, math.nan)),
              st.sampled_from(ALLOWED_MODES).map(float)),
    st.tuples(st.just("speed"), bad_speed),
    st.tuples(st.just("unknown_cmd"), st.integers(30_000, 65_535)),
    st.tuples(st.just("target_bad_coord"), st.one_of(st.tuples(bad_coord, finite), st.tuples(finite, bad_coord))),
    st.tuples(st.just("target_bad_mask"), bad_mask),
    st.tuples(st.just("target_bad_frame"), st.integers(0, 255).filter(lambda f: f not in SUPPORTED_FRAMES)),
    st.tuples(st.just("target_not_for_me"), st.integers(2, 255)),
    st.tuples(st.just("set_mode_msg"), st.integers(0, 2**32 - 1).filter(lambda m: m not in ALLOWED_MODES)),
)

#: each gets one COMMAND_ACK, not ACCEPTED (SET_MODE too: ArduPilot acks it as command 11)
COMMANDS = ("arm", "set_mode_cmd", "set_mode_cmd_noflag", "speed", "unknown_cmd", "set_mode_msg")


def good_target(gcs, dx: float = 0.01):
    return gcs.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_OFFSET_NED, 3580, dx, 0.0, 0.0,
                                                    0, 0, 0, 0, 0, 0, 0, 0)


def sitl_frame(spec, gcs) -> bytes:
    kind = spec[0]
    pack = lambda msg, mav=gcs: bytes(msg.pack(mav))  # noqa: E731
    cl = lambda cmd, *p: gcs.command_long_encode(1, 1, cmd, 0, *(list(p) + [0.0] * (7 - len(p))))  # noqa: E731
    if kind == "bytes":
        return spec[1]
    if kind == "truncated":
        full = pack(good_target(gcs))
        return full[:max(1, int(spec[1] * len(full)))]
    if kind == "bad_crc":
        full = bytearray(pack(good_target(gcs)))
        full[1 + spec[1] % (len(full) - 1)] ^= spec[2]
        return bytes(full)
    if kind == "wrong_system":
        other = new_mavlink(spec[1], 190)
        msg = {"target": good_target(other), "rtl": other.command_long_encode(1, 1, 20, 0, 0, 0, 0, 0, 0, 0, 0),
               "mode": other.command_long_encode(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)}[spec[2]]
        return pack(msg, other)
    if kind == "arm":
        return pack(cl(M.MAV_CMD_COMPONENT_ARM_DISARM, spec[1]))
    if kind in ("set_mode_cmd", "set_mode_cmd_noflag"):
        return pack(cl(M.MAV_CMD_DO_SET_MODE, spec[1], spec[2]))
    if kind == "speed":
        return pack(cl(M.MAV_CMD_DO_CHANGE_SPEED, 1, spec[1]))
    if kind == "unknown_cmd":
        return pack(cl(spec[1], 1, 1))
    target = lambda frame=M.MAV_FRAME_LOCAL_NED, mask=3580, x=0.05, y=0.0, ts=1: pack(  # noqa: E731
        gcs.set_position_target_local_ned_encode(0, ts, 1, frame, mask, x, y, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    if kind == "target_bad_coord":
        return target(x=spec[1][0], y=spec[1][1])
    if kind == "target_bad_mask":
        return target(mask=spec[1])
    if kind == "target_bad_frame":
        return target(frame=spec[1])
    if kind == "target_not_for_me":
        return target(ts=spec[1])
    if kind == "set_mode_msg":
        return pack(gcs.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, spec[1]))
    raise AssertionError(kind)


@pytest.fixture
def rover_rig(zenoh_session):
    rover = Rover(PAPER, vehicle=1, seed=5, params={"SYSID_ENFORCE": 1})
    out = Collector()
    rover.transports.append(out)
    link = MavlinkLink(zenoh_session, 1, side="vehicle", source_system=1, source_component=1)
    clock = [1000.0]
    link.add_callback(lambda msg: rover.handle(msg, clock[0]))
    rover.start(clock[0])
    gcs = new_mavlink(GCS, 191)
    for cmd, p1, p2 in ((M.MAV_CMD_DO_SET_MODE, 1, 15), (M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0)):
        link._handle(bytes(gcs.command_long_encode(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0).pack(gcs)))
    assert rover.mode == 15 and rover.armed
    try:
        yield rover, link, gcs, out, clock
    finally:
        link.close()


def drive(rover: Rover, clock) -> None:
    while rover.busy:
        clock[0] += 0.001
        rover.advance(20_000, clock[0])


def test_fuzz_sitl_mavlink_in(rover_rig, nightly):
    rover, link, gcs, out, clock = rover_rig

    def counted() -> int:
        return sum(n for k, n in link.stats.items() if k in LINK_REJECTS) + rover.rejected_sysid

    @settings(max_examples=(10 if nightly else 1) * CI_INPUTS // BATCH, deadline=None, derandomize=not nightly,
              database=None, suppress_health_check=list(HealthCheck))
    @given(st.lists(sitl_spec, min_size=BATCH, max_size=BATCH))
    def run(specs):
        for spec in specs:
            before, c0, n_out = rover_fingerprint(rover), counted(), len(out.msgs)
            clock[0] += 0.001
            link._handle(sitl_frame(spec, gcs))
            rover.service(clock[0])
            assert rover_fingerprint(rover) == before, spec
            replies = out.msgs[n_out:]
            acks = [m for m in replies if m.get_type() == "COMMAND_ACK"]
            if spec[0] in COMMANDS:
                assert len(acks) == 1 and acks[0].result != M.MAV_RESULT_ACCEPTED, (spec, acks)
            else:
                assert not [a for a in acks if a.result == M.MAV_RESULT_ACCEPTED], spec
            if spec[0] in ("truncated", "bad_crc", "bytes", "wrong_system"):
                assert counted() > c0, spec
            if spec[0].startswith("target_bad"):
                assert any(m.get_type() == "STATUSTEXT" and b"Target" in bytes(m.text, "ascii")
                           if isinstance(m.text, str) else b"Target" in m.text for m in replies), spec
            TALLY["sitl mavlink/in"] += 1
        # a valid target right after: the rover drives it
        legs, pos = rover.legs_completed, tuple(rover.true_pos)
        link._handle(bytes(good_target(gcs).pack(gcs)))
        drive(rover, clock)
        assert rover.legs_completed == legs + 1 and tuple(rover.true_pos) != pos

    run()
    assert link.stats["bad_crc"] > 0 and link.stats["garbage"] > 0 and rover.rejected_sysid > 0


def test_fuzz_sitl_over_zenoh(nightly):
    """The running SITL (lockstep, Zenoh transport) fed bad frames on mavlink/in: truth
    position unchanged; then a valid target moves it."""
    from test_fuzz_service import _examples

    n = 5000 if nightly else 1000
    pair = open_zenoh_pair()
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=2, lockstep=True, params=(("SYSID_ENFORCE", 1),)),
                       session=pair.b)
    try:
        sitl.start()
        gcs_link = MavlinkLink(pair.a, 1, side="gcs", source_system=GCS, source_component=191)
        raw = pair.a.declare_publisher(keys.mavlink_in("robustloc", 1), congestion_control=zenoh.CongestionControl.BLOCK)
        assert gcs_link.wait_for_peer(5) and wait_until(lambda: raw.matching_status.matching, 5)
        gcs = gcs_link.mav
        gcs_link.send(gcs.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0, 0, 0))
        gcs_link.send(gcs.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        assert wait_until(lambda: sitl.state().armed and sitl.state().mode == 15, 5)
        before = sitl.state()
        specs = _examples(sitl_spec, n)
        for spec in specs:
            raw.put(sitl_frame(spec, gcs))
        # a probe behind them on the same key: once answered, every bad frame was handled
        gcs_link.send(gcs.param_request_read_encode(1, 1, b"SYSID_ENFORCE", -1))
        assert gcs_link.recv_match("PARAM_VALUE", timeout=10) is not None
        after = sitl.state()
        assert after.true == before.true and after.believed == before.believed
        assert (after.mode, after.armed, after.legs_completed) == (before.mode, before.armed, before.legs_completed)
        stats = sitl._owned[0].link.stats
        assert stats["bad_crc"] > 0 and sitl.rover.rejected_sysid > 0
        gcs_link.send(good_target(gcs, 0.05))
        assert wait_until(lambda: sitl.state().legs_completed == before.legs_completed + 1, 5)
        assert sitl.state().true != before.true
        TALLY["zenoh sitl mavlink/in"] += len(specs)
        gcs_link.close()
    finally:
        sitl.stop()
        pair.b.close()
        pair.a.close()
