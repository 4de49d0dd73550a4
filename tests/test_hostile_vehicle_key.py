"""Hostile MAVLink on a driven vehicle's own Zenoh key (``robustloc/1/mavlink/out``), from a
peer of its own, while the service drives the SITL rover: heartbeats saying MANUAL, disarmed,
from system 0 (the broadcast id, no vehicle's), from another system claiming the autopilot's
component, as MAVLink 1 frames, and a flood of 5 000 of them. None is the vehicle's (its
system and component are ``SYSID_THISMAV`` and ``autopilot_component``), so none pauses it,
each is counted, and the vehicle's own heartbeat is never lost behind the flood. The
framing faults (bad CRC, truncated, unknown id, split samples): tests/test_bridges_link.py,
tests/test_bridges_router.py; signing's wrong key and replay: tests/test_bridges_signing.py."""

from __future__ import annotations

import contextlib

import zenoh
from pymavlink.dialects.v10 import ardupilotmega as M1
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import open_zenoh_pair, wait_until, zenoh_config
from robustloc.bridges import keys
from robustloc.bridges.autopilot import MANUAL
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle


def _manual_disarmed(mav) -> bytes:
    """An ArduPilot Rover's heartbeat, MANUAL and disarmed, packed by ``mav`` (its ids, its MAVLink version)."""
    return bytes(mav.heartbeat_encode(M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                      M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL, M.MAV_STATE_STANDBY).pack(mav))


@contextlib.contextmanager
def _driven_with_a_peer(tmp_path, seed: int, **config):
    """A service driving the SITL rover over real Zenoh, the mission started (3 steps), and a
    peer of its own with a publisher on the vehicle's ``mavlink/out`` key: (service, rover, publisher)."""
    pair = open_zenoh_pair()
    cfg = ServiceConfig(vehicles=(1,), max_steps=400, candidates=36, journal=str(tmp_path / "j.db"), **config)
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=seed, lockstep=False), session=pair.b)
    try:
        with Service(cfg, session=pair.a) as svc, sitl:
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 3, 30), "the mission did not start"
            peer = zenoh.open(zenoh_config(connect=(pair.endpoint,)))
            try:
                assert wait_until(lambda: list(peer.info.peers_zid()), 10)
                pub = peer.declare_publisher(keys.mavlink_out("robustloc", 1),
                                             congestion_control=zenoh.CongestionControl.BLOCK)
                yield svc, sitl, pub
                pub.undeclare()
            finally:
                peer.close()
    finally:
        pair.b.close()
        pair.a.close()


def test_impostor_heartbeats_and_a_flood_on_the_vehicles_key_change_nothing_and_are_counted(tmp_path):
    with _driven_with_a_peer(tmp_path, seed=3, heartbeat_timeout=2.0) as (svc, sitl, pub):
        vs, c = svc.core.vehicles[1], svc.core.counters
        frames = {"system 0": _manual_disarmed(M.MAVLink(None, srcSystem=0, srcComponent=1)),
                  "system 7 as component 1": _manual_disarmed(M.MAVLink(None, srcSystem=7, srcComponent=1)),
                  "MAVLink 1, system 7": _manual_disarmed(M1.MAVLink(None, srcSystem=7, srcComponent=1))}
        steps = vs.steps
        for frame in frames.values():
            pub.put(frame)
        for _ in range(5_000):
            pub.put(frames["system 0"])
        # each counted as another system's (the MAVLink 1 frame too), none taken as the vehicle's
        assert wait_until(lambda: c["mavlink.wrong_system"] >= 5_003, 60), c["mavlink.wrong_system"]
        assert wait_until(lambda: vs.steps >= steps + 3, 60), "the mission did not go on"
        assert vs.control == "service", vs.control_reason
        assert c["vehicle.paused_by_operator"] == 0 and c["vehicle.heartbeat_lost"] == 0, dict(c)
        assert {0, 7} <= vs.other_systems, vs.other_systems
        assert sitl.state().armed and sitl.state().mode != MANUAL


def test_the_vehicles_accepted_set_mode_to_another_station_is_a_takeover(tmp_path):
    """Behind MAVProxy (which forwards every frame its master sends) the service hears the
    vehicle's answers to another station. A SET_MODE *message* (Mission Planner's mode
    buttons) is acked as COMMAND_ACK command 11, its message id: accepted for system 255, the
    human took the vehicle, as with DO_SET_MODE, even when no heartbeat ever shows another
    mode (GUIDED again, or a flip the heartbeat missed). A refused one changes nothing."""
    with _driven_with_a_peer(tmp_path, seed=4) as (svc, sitl, pub):
        vs, c = svc.core.vehicles[1], svc.core.counters
        vehicle = M.MAVLink(None, srcSystem=1, srcComponent=1)   # the autopilot's ids, as forwarded

        def ack(result: int, station: int) -> bytes:
            return bytes(vehicle.command_ack_encode(M.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, station,
                                                    190).pack(vehicle))
        others = c["mavlink.ack_for_other"]
        pub.put(ack(M.MAV_RESULT_DENIED, 255))
        assert wait_until(lambda: c["mavlink.ack_for_other"] >= others + 1, 20)
        assert vs.control == "service", vs.control_reason   # refused: the vehicle's own business
        pub.put(ack(M.MAV_RESULT_ACCEPTED, 255))
        assert wait_until(lambda: vs.control == "paused-by-operator", 20), (vs.control, dict(c))
        assert "system 255 commanded it (SET_MODE (11), accepted)" in vs.control_reason, vs.control_reason
