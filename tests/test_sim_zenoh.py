"""The SITL rover over real Zenoh: a gcs-side MavlinkLink drives it, bearings,
camera frames and truth arrive on their keys."""

from __future__ import annotations

import json
import math
import queue

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges import keys
from robustloc.bridges.detector import detect_source
from robustloc.bridges.frames import decode_frame
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.messages import Bearing
from robustloc.sim.ardupilot import GUIDED, POSITION_ONLY_MASK
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle


def _command(link, command, *params, timeout: float = 3.0):
    p = list(params) + [0.0] * (7 - len(params))
    link.send(link.mav.command_long_encode(1, 1, command, 0, *p))
    return link.recv_match("COMMAND_ACK", timeout=timeout, condition=lambda m: m.command == command)


def _get(q: queue.Queue, what: str, sitl: SitlVehicle, timeout: float = 10.0):
    try:
        return q.get(timeout=timeout)
    except queue.Empty:
        raise AssertionError(f"no {what} within {timeout} s; rover {sitl.state()}, "
                             f"sink errors {sitl.rover.sink_errors}") from None


def test_gcs_link_drives_rover_and_bearing_arrives(zenoh_pair):
    rover_session, gcs_session = zenoh_pair.a, zenoh_pair.b
    bearings: queue.Queue = queue.Queue()
    frames: queue.Queue = queue.Queue()
    truth: queue.Queue = queue.Queue()
    subs = [gcs_session.declare_subscriber(keys.bearing("robustloc", 1), lambda s: bearings.put(bytes(s.payload.to_bytes()))),
            gcs_session.declare_subscriber(keys.camera("robustloc", 1), lambda s: frames.put(bytes(s.payload.to_bytes()))),
            gcs_session.declare_subscriber(keys.sim_truth("robustloc"), lambda s: truth.put(bytes(s.payload.to_bytes())))]
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(seed=4, camera=True), session=rover_session)
    with sitl, MavlinkLink(gcs_session, 1, side="gcs", source_system=255, source_component=190) as link:
        link.send(link.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        hb = link.recv_match("HEARTBEAT", timeout=5)
        assert hb is not None and hb.type == M.MAV_TYPE_GROUND_ROVER
        assert _command(link, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED).result == \
            M.MAV_RESULT_ACCEPTED
        assert _command(link, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        # arming takes the first look: a bearing (and a frame) at the start pose
        assert Bearing.from_bytes(_get(bearings, 'arming bearing', sitl)).time == 0.0
        assert decode_frame(_get(frames, 'arming frame', sitl))[1].time == 0.0
        link.send(link.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
                                                                0.01, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        pos = link.recv_match("LOCAL_POSITION_NED", timeout=5, condition=lambda m: abs(m.x - 0.01) < 1e-6)
        assert pos is not None
        b = Bearing.from_bytes(_get(bearings, 'bearing', sitl))
        assert b.vehicle == 1 and b.frame == "world" and b.sensor == "goniometer"
        assert b.time == pytest.approx(pos.time_boot_ms / 1000.0)
        assert b.sigma == pytest.approx(math.radians(10.0) / math.sqrt(3.0))
        # the source (0, 1) is east of the robot: azimuth near +90 deg, within the 10 deg bound
        assert abs(b.azimuth - math.pi / 2) < math.radians(10.0) + math.radians(1.0)

        image, meta = decode_frame(_get(frames, 'camera frame', sitl))
        assert meta.vehicle == 1 and meta.time == pytest.approx(b.time)
        det = detect_source(image, meta.camera)
        assert det.ok and abs(det.azimuth - math.pi / 2) < math.radians(12.0)

        records = []
        while len(records) < 1 or records[-1]["event"] != "arrival":
            records.append(json.loads(_get(truth, 'truth record', sitl)))
        arrival = records[-1]
        assert arrival["believed"][0] == pytest.approx(0.01, abs=1e-6)
        assert arrival["bearing"]["measured"] == pytest.approx(b.azimuth)
    for s in subs:
        s.undeclare()


def test_signed_link_obeys_signed_gcs_and_ignores_unsigned(zenoh_pair, tmp_path):
    from robustloc.bridges.signing import SigningConfig, generate_key_file

    key = generate_key_file(str(tmp_path / "fleet.key"))
    rover_signing = SigningConfig(key_file=key, timestamp_file=str(tmp_path / "rover.ts"))
    gcs_signing = SigningConfig(key_file=key, link_id=1, timestamp_file=str(tmp_path / "gcs.ts"))
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(seed=4), session=zenoh_pair.a, signing=rover_signing)
    with sitl, \
            MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=250, source_component=190) as plain, \
            MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=190,
                        signing=gcs_signing) as signed:
        assert signed.recv_match("HEARTBEAT", timeout=5) is not None  # the rover signs, we verify
        # unsigned: dropped by the rover's link (no ack within a second; a signed one takes ms)
        assert _command(plain, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=1.0) is None
        assert not sitl.state().armed
        ack = _command(signed, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED and sitl.state().armed
