"""The SITL's MAVLink system id is its SYSID_THISMAV, as ArduPilot's: a default given at
start (``robustloc sim --param SYSID_THISMAV=N``) is the id it boots with, a PARAM_SET of
it takes effect at the next reboot. ``--vehicle`` stays the rover's key and scenario start,
so a rover whose id is not its key's is what a mis-set bridge looks like to the service.
On the vehicle's own system id only its autopilot's component is the vehicle: other
components' frames (a companion computer, a gimbal, a ground station) are not its state.
Real SITL, pymavlink over a real UDP socket; the service over real Zenoh."""

from __future__ import annotations

import math

import pytest

from conftest import free_port, open_zenoh_pair, query_json, wait_until, zenoh_config
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M
import zenoh

from robustloc.bridges import keys
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.ardupilot import GUIDED
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle


def _heartbeat_from(conn, timeout: float = 5.0) -> int | None:
    """The system id of the next HEARTBEAT of an autopilot (not our own station's)."""
    msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout)
    return None if msg is None else msg.get_srcSystem()


def _command(conn, target: int, command: int, *params: float):
    conn.mav.command_long_send(target, 1, command, 0, *(list(params) + [0.0] * (7 - len(params))))
    return conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)


def test_sysid_thismav_given_at_start_is_the_system_id_and_a_param_set_takes_effect_at_reboot():
    port = free_port("udp")
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    conn.mav = M.MAVLink(conn, srcSystem=255, srcComponent=190)
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    try:
        cfg = SitlConfig(vehicle=1, seed=3, lockstep=False, udp=(f"udpout:127.0.0.1:{port}",),
                         params=(("SYSID_THISMAV", 2),))
        with SitlVehicle(PRESETS["paper-2016"], cfg) as sitl:
            assert wait_until(lambda: _heartbeat_from(conn, 1.0) == 2, 10)
            assert sitl.rover.system == 2 and sitl.rover.vehicle == 1
            # a command for system 1 is not for it; one for system 2 is
            conn.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
            ack = _command(conn, 1, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
            assert ack is None and sitl.state().mode != GUIDED
            ack = _command(conn, 2, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            assert wait_until(lambda: sitl.state().mode == GUIDED, 5)
            # a new id is stored at once and used from the next boot on
            conn.mav.param_set_send(2, 1, b"SYSID_THISMAV", 3, M.MAV_PARAM_TYPE_INT16)
            assert wait_until(lambda: int(sitl.rover.params["SYSID_THISMAV"]) == 3, 5)
            assert _heartbeat_from(conn) == 2
            ack = _command(conn, 2, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
            assert wait_until(lambda: sitl.rover.reboots == 1, 5)
            assert wait_until(lambda: _heartbeat_from(conn, 1.0) == 3, 10)
            assert sitl.rover.system == 3
    finally:
        conn.close()


def test_a_rover_whose_sysid_is_not_its_keys_is_named_by_the_waiting_service(tmp_path):
    """``robustloc sim --vehicle 1 --param SYSID_THISMAV=2``: its frames come on vehicle 1's
    key from system 2; the service never takes them for vehicle 1's and says whose they are."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"))
    try:
        cfg = SitlConfig(vehicle=1, seed=3, lockstep=False, params=(("SYSID_THISMAV", 2),))
        with Service(config, session=pair.a) as svc, SitlVehicle(PRESETS["paper-2016"], cfg, session=pair.b):
            assert wait_until(lambda: "frames of system 2 come on vehicle 1's key" in (svc.waiting_report() or ""),
                              15, interval=0.2), svc.waiting_report()
            assert svc.core.vehicles[1].link == "waiting" and svc.core.counters["mavlink.wrong_system"] >= 1
    finally:
        pair.b.close()
        pair.a.close()


def test_two_rovers_with_one_system_id_are_named_in_health_not_only_taken_for_an_operator(tmp_path):
    """A second SITL booted as vehicle 1 (a vehicle id collision: two autopilots with one
    SYSID_THISMAV) beside the one the service drives: its heartbeats (MANUAL, disarmed) pause
    vehicle 1 by its operator, which is safe, but health said "ok". Its telemetry on a clock of
    its own, interleaved with the first's, now makes health degraded, naming the collision."""
    pair = open_zenoh_pair()
    third = zenoh.open(zenoh_config(connect=(pair.endpoint,)))
    config = ServiceConfig(vehicles=(1,), max_steps=0, candidates=36, journal=str(tmp_path / "j.db"))
    first = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=5, lockstep=False), session=pair.b)
    second = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=6, lockstep=False), session=third)
    try:
        with Service(config, session=pair.a) as svc, first:
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 2, 30)
            assert svc.core.health(worker_alive=True)["status"] == "ok"
            with second:
                assert wait_until(lambda: any("two clocks" in r for r in
                                              svc.core.health(worker_alive=True)["reasons"]), 20), \
                    svc.core.health(worker_alive=True)
                health = svc.core.health(worker_alive=True)
                assert health["status"] == "degraded" and health["vehicles_paused_by_operator"] == [1]
                assert svc.core.counters["vehicle.two_clocks"] == 1
                assert svc.core.vehicles[1].link != "rebooted"
    finally:
        third.close()
        pair.a.close()
        pair.b.close()


@pytest.mark.parametrize("system, component, kind, mav_type, mav_autopilot, theirs", [
    (1, 1, "HEARTBEAT", M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA, True),   # ArduPilot Rover
    (1, 1, "HEARTBEAT", M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_PX4, True),            # PX4 rover
    (1, 1, "HEARTBEAT", M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, False),               # a station on 1/1
    (1, 1, "HEARTBEAT", M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_ARDUPILOTMEGA, False),
    (1, 1, "HEARTBEAT", M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_INVALID, False),
    (1, 1, "HEARTBEAT", M.MAV_TYPE_CAMERA, M.MAV_AUTOPILOT_GENERIC, False),
    (1, 2, "HEARTBEAT", M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA, False),  # a second autopilot
    (2, 1, "HEARTBEAT", M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA, False),  # another system
    (1, 1, "LOCAL_POSITION_NED", None, None, True),
    (1, 154, "ATTITUDE", None, None, False),                                              # a gimbal
    (1, 191, "LOCAL_POSITION_NED", None, None, False),                                    # a companion
    (1, 191, "COMMAND_ACK", None, None, False),
])
def test_the_vehicles_messages_are_its_autopilots_component_1_heartbeats_that_say_so(
        system, component, kind, mav_type, mav_autopilot, theirs):
    from robustloc.bridges import autopilot
    from robustloc.bridges.mavlink_link import new_mavlink

    mav = new_mavlink(system, component)
    msg = {"HEARTBEAT": lambda: mav.heartbeat_encode(mav_type, mav_autopilot, 0, 0, 4),
           "LOCAL_POSITION_NED": lambda: mav.local_position_ned_encode(1000, 1.0, 2.0, 0, 0, 0, 0),
           "ATTITUDE": lambda: mav.attitude_encode(1000, 0, 0, 0.5, 0, 0, 0),
           "COMMAND_ACK": lambda: mav.command_ack_encode(M.MAV_CMD_DO_SET_MODE, 0, 0, 0, 77, 1)}[kind]()
    parsed = new_mavlink(0, 0).parse_buffer(bytes(msg.pack(mav)))[0]   # as the link decodes it
    assert autopilot.from_autopilot(parsed, 1) is theirs


def _components_frames(t_ms: int) -> list[bytes]:
    """One round of what other components on system 1 send (each on a clock of its own from
    0, at positions and modes that are not the rover's): a companion computer (191) with
    everything the service takes as a vehicle's state, a gimbal (154), a second
    autopilot-like component (2: a rover's heartbeat, MANUAL disarmed, and positions), a
    ground station given system id 1 (190, MAV_COMP_ID_MISSIONPLANNER; MAVProxy's default is 230), and a heartbeat of
    component 1 that says it is a ground station's."""
    from robustloc.bridges.mavlink_link import new_mavlink

    companion, gimbal, second, station, gcs_on_1 = (new_mavlink(1, c) for c in (191, 154, 2, 190, 1))
    msgs = [
        (companion, companion.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 4)),
        (companion, companion.local_position_ned_encode(t_ms, 40.0, -30.0, 0, 0, 0, 0)),
        (companion, companion.attitude_encode(t_ms, 0, 0, 2.5, 0, 0, 0)),
        (companion, companion.system_time_encode(1_000_000 * 1_000_000, t_ms)),
        (companion, companion.position_target_local_ned_encode(t_ms, M.MAV_FRAME_LOCAL_NED, 3580, 9.0, 9.0, 0,
                                                               0, 0, 0, 0, 0, 0, 0, 0)),
        (companion, companion.command_ack_encode(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED, 0, 0, 77, 1)),
        (companion, companion.mission_ack_encode(77, 1, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)),
        (companion, companion.gps_global_origin_encode(100000000, 200000000, 600000, 0)),
        (companion, companion.global_position_int_encode(t_ms, 100000000, 200000000, 600000, 0, 0, 0, 0, 0)),
        (companion, companion.statustext_encode(M.MAV_SEVERITY_INFO, b"companion computer up")),
        (gimbal, gimbal.heartbeat_encode(M.MAV_TYPE_GIMBAL, M.MAV_AUTOPILOT_INVALID, 0, 0, 4)),
        (gimbal, gimbal.attitude_encode(t_ms, 0, 0, -1.0, 0, 0, 0)),
        (second, second.heartbeat_encode(M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, 4)),
        (second, second.local_position_ned_encode(t_ms, -20.0, 15.0, 0, 0, 0, 0)),
        (station, station.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 4)),
        (gcs_on_1, gcs_on_1.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 4)),
    ]
    return [bytes(m.pack(mav)) for mav, m in msgs]


def test_other_components_on_the_vehicles_system_id_are_never_taken_as_the_vehicles(tmp_path):
    """Over real Zenoh, beside the SITL rover (system 1, component 1), a companion process
    publishes on the rover's own ``mavlink/out`` key the frames of other components of
    system 1 (:func:`_components_frames`), from before the rover is heard to the end of the
    mission: their positions, clocks, modes, acks, reported target, origin and status text
    are none of the vehicle's. The mission runs as without them (no reboot, no operator's
    takeover, the rover's own origin and status), each component is counted and named once
    on diagnostics, and ``service/state`` lists them."""
    import threading

    from robustloc.bridges import keys
    from robustloc.bridges.mavlink_link import MavlinkLink

    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=8, candidates=36, journal=str(tmp_path / "j.db"))
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=3, lockstep=True), session=pair.b)
    others = MavlinkLink(pair.b, 1, side="vehicle", source_system=1, source_component=191, recv_queue=False)
    stop, rounds = threading.Event(), [0]

    def publish() -> None:
        while not stop.is_set():
            for frame in _components_frames(50 * rounds[0]):
                others.send_raw(frame)
            rounds[0] += 1
            stop.wait(0.05)

    sender = threading.Thread(target=publish, daemon=True)
    try:
        with Service(config, session=pair.a) as svc:
            c = svc.core.counters
            sender.start()
            # before the rover is heard: nothing of theirs is a first position, mode or origin
            assert wait_until(lambda: c["mavlink.other_component"] >= 3 * 16, 20), dict(c)
            vs = svc.core.vehicles[1]
            assert vs.link == "waiting" and vs.first_position is None and vs.origin is None, vs.link
            assert wait_until(lambda: "frames of component 1, 2, 154, 190, 191 of system 1 come, none of them its "
                              "autopilot's" in (svc.waiting_report() or ""), 10), svc.waiting_report()
            with sitl:
                assert svc.wait(timeout=90), svc.core.mission_status()
                ours = sitl.state()
            stop.set()
            sender.join(5)
            state = query_json(pair.b, keys.service_queryable("robustloc", "state"))
            reasons = [r.reason for r in svc.core.rejections if "component" in r.reason]
            counters, origin, status_text = dict(c), vs.origin, vs.status_text
    finally:
        stop.set()
        others.close()
        pair.b.close()
        pair.a.close()
    v = state["vehicles"]["1"]
    assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {"1": 8}, state["mission"]
    assert v["link"] != "rebooted" and v["control"] == "service", v
    for name in ("vehicle.rebooted", "vehicle.paused_by_operator", "vehicle.two_clocks", "mavlink.attitude_clock_back",
                 "mavlink.telemetry_out_of_order", "mavlink.ack_for_other", "mavlink.mission_ack_for_other",
                 "vehicle.origin_mismatch"):
        assert counters.get(name, 0) == 0, (name, counters)
    assert counters["mavlink.other_component"] >= 16 * rounds[0] // 2, (counters["mavlink.other_component"], rounds)
    assert v["other_components"] == [1, 2, 154, 190, 191], v
    assert origin is None or abs(origin[0] - 10.0) > 1.0, origin   # the rover's own, if it sent one
    assert status_text != "companion computer up"
    assert math.dist(v["position"], ours.believed[:2]) < 0.05, (v["position"], ours)   # its own position
    # each component named once, with why (the first of its messages; for the one whose heartbeat
    # says it is an autopilot, that heartbeat, with the setting that would make it the vehicle's)
    assert len(reasons) == 5 and all("not taken as the vehicle's" in r for r in reasons), reasons
    assert any("component 1 that is no autopilot's" in r for r in reasons), reasons
    assert [r for r in reasons if "set autopilot_component" in r] == [
        "vehicle 1: a HEARTBEAT of an autopilot (type 10, autopilot 3) on component 2, not autopilot_component 1: "
        "not taken as the vehicle's; if it is its autopilot, set autopilot_component = 2"], reasons
    assert v["other_autopilots"] == [2] and v["not_rover"] is None, v


def test_an_autopilot_on_another_component_is_the_vehicle_only_when_autopilot_component_names_it(tmp_path):
    """The SITL rover with MAV_COMP_ID 2 (a PX4's changed MAV_COMP_ID, or an autopilot on
    another component) over real Zenoh: a service with the default autopilot_component (1)
    takes none of its frames and commands it nothing, and says which setting would make it
    the vehicle's; with autopilot_component = 2 the mission runs, every command addressed to
    component 2 (the rover obeys only those)."""
    pair = open_zenoh_pair()
    sitl = SitlVehicle(PRESETS["paper-2016"],
                       SitlConfig(vehicle=1, seed=3, lockstep=True, params=(("MAV_COMP_ID", 2),)), session=pair.b)
    try:
        with sitl:
            assert sitl.rover.component == 2
            config = ServiceConfig(vehicles=(1,), max_steps=5, candidates=36, journal=str(tmp_path / "one.db"))
            with Service(config, session=pair.a) as svc:
                hint = ("(component 2 of system 1 heartbeats as an autopilot: autopilot_component = 2 "
                        "if it is the vehicle's)")
                assert wait_until(lambda: hint in (svc.waiting_report() or ""), 20), svc.waiting_report()
                c = svc.core.counters
                assert wait_until(lambda: c["mavlink.other_component"] >= 20, 20), dict(c)
                vs = svc.core.vehicles[1]
                assert vs.link == "waiting" and vs.first_position is None and vs.mode is None, vs.link
                assert not [k for k in c if k.startswith("command.")], dict(c)
                assert svc.core.health(worker_alive=True)["vehicles_waiting"] == [1]
            assert not sitl.state().armed and sitl.state().mode_name != "GUIDED", sitl.state()
            config = ServiceConfig(vehicles=(1,), max_steps=5, candidates=36, journal=str(tmp_path / "two.db"),
                                   autopilot_component=2)
            with Service(config, session=pair.a) as svc:
                assert svc.wait(timeout=90), svc.core.mission_status()
                state = query_json(pair.b, keys.service_queryable("robustloc", "state"))
                counters = dict(svc.core.counters)
            legs = sitl.state().legs_completed
    finally:
        pair.b.close()
        pair.a.close()
    v = state["vehicles"]["1"]
    assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {"1": 5}, state["mission"]
    assert v["control"] == "service" and v["other_components"] == [] and legs >= 5, (v, legs)
    assert counters.get("mavlink.other_component", 0) == 0 and counters["command.target"] >= 5, counters
