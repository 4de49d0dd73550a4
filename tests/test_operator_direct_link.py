"""A ground station on its own link to the vehicle (a telemetry radio: the service hears
only what the vehicle sends on every link, never its answers to that station, which Rover
sends on the asking link only) takes it with a "fly to here": the destination the vehicle
reports (POSITION_TARGET_GLOBAL_INT, as ArduPilot Rover streams it in GUIDED) pauses it; the
service's own targets never do (docs/reliability.md#a-ground-station-on-its-own-link). The
guided waypoint's MISSION_ACK, heard behind MAVProxy: tests/test_sim_mission.py."""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import free_port, open_zenoh_pair, query_json, wait_until
from robustloc.bridges import keys
from robustloc.bridges.autopilot import GUIDED, RTL
from robustloc.bridges.geodesy import geodetic_to_local, local_to_geodetic
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.ardupilot import POSITION_ONLY_MASK
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle

STANDS = 3.0   # s the operator's choice must stand: past the arrival timeout and re-sends


@contextlib.contextmanager
def stations_beside_the_service(tmp_path, systems=(255,), seed: int = 7, params: tuple = (), **config):
    """The service driving a SITL rover (seeded ``seed``, parameters ``params``) over Zenoh, and
    one ground station per system id in ``systems``, each on a UDP link of its own to the rover,
    which the service does not hear; yields (service, sitl, [stations], zenoh pair) once the
    mission has made three steps."""
    ports = [free_port("udp") for _ in systems]
    pair = open_zenoh_pair()
    cfg = ServiceConfig(**{"vehicles": (1,), "max_steps": 0, "candidates": 36, "journal": str(tmp_path / "j.db"),
                           "arrival_timeout": 1.0, **config})
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=seed, lockstep=False, params=params,
                                                         udp=tuple(f"udpout:127.0.0.1:{p}" for p in ports)),
                       session=pair.b)
    stations = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{p}", source_system=s, source_component=190)
                for p, s in zip(ports, systems)]
    try:
        with Service(cfg, session=pair.a) as svc, sitl:
            assert all(gcs.wait_heartbeat(timeout=10) for gcs in stations)
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 3, 30), "the mission did not start"
            yield svc, sitl, stations, pair
    finally:
        for gcs in stations:
            gcs.close()
        pair.b.close()
        pair.a.close()


@contextlib.contextmanager
def station_beside_the_service(tmp_path, seed: int = 7, station: int = 255, params: tuple = (), **config):
    """:func:`stations_beside_the_service` with one station (system ``station``); yields
    (service, sitl, station, zenoh pair)."""
    with stations_beside_the_service(tmp_path, (station,), seed, params, **config) as (svc, sitl, stations, pair):
        yield svc, sitl, stations[0], pair


def _send_goto(gcs, kind: str, goal, origin) -> tuple[float, float]:
    """What a ground station sends for "fly to here" at ``goal`` (m, LOCAL_NED); returns the
    point it names (m, LOCAL_NED): a float MISSION_ITEM's degrees are float32, which round
    a latitude near 35° to 4e-6° (0.4 m)."""
    lat, lon = local_to_geodetic(goal[0], goal[1], origin[0], origin[1])
    lat_i, lon_i = int(round(lat * 1e7)), int(round(lon * 1e7))
    if kind == "mission-item":      # MAVProxy guided, Mission Planner Fly To Here, QGC go-to
        gcs.mav.mission_item_int_send(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 2, 1,
                                      0, 0, 0, 0, lat_i, lon_i, 0, 0)
    elif kind == "mission-item-float":   # DroidPlanner, Tower: MISSION_ITEM, lat and lon in float degrees
        gcs.mav.mission_item_send(1, 1, 0, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 2, 1, 0, 0, 0, 0, lat, lon, 0)
        return geodetic_to_local(float(np.float32(lat)), float(np.float32(lon)), origin[0], origin[1])
    elif kind == "global":
        gcs.mav.set_position_target_global_int_send(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                    POSITION_ONLY_MASK, lat_i, lon_i, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    else:
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
                                                   goal[0], goal[1], 0, 0, 0, 0, 0, 0, 0, 0, 0)
    return goal[0], goal[1]


@pytest.mark.parametrize("kind", ["mission-item", "mission-item-float", "global", "local"])
def test_a_fly_to_here_over_the_stations_own_link_pauses_the_vehicle_and_stands(tmp_path, kind):
    """Every way of giving the destination is seen by the destination the rover reports; the
    guided waypoint's MISSION_ACK went to the station's link only, unheard."""
    why = "reports a guided target"
    with station_beside_the_service(tmp_path) as (svc, sitl, gcs, pair):
        vs, c = svc.core.vehicles[1], svc.core.counters
        here = sitl.state().believed
        goal = (here[0] + 0.5, here[1])
        # one "fly to here" may cross the service's next target on the wire and lose to
        # it before any report shows it (docs: what is not detected); the operator clicks again
        deadline = time.monotonic() + 15
        while vs.control != "paused-by-operator" and time.monotonic() < deadline:
            _send_goto(gcs, kind, goal, sitl.rover.origin)
            wait_until(lambda: vs.control == "paused-by-operator", 1.0)
        assert vs.control == "paused-by-operator", "the operator's fly-to-here was not seen"
        assert why in vs.control_reason, vs.control_reason
        assert c["mavlink.mission_ack_for_other"] == 0 and c["mavlink.ack_for_other"] == 0, dict(c)
        health = keys.service_queryable("robustloc", "health")   # a snapshot, refreshed by the worker
        assert wait_until(lambda: query_json(pair.b, health)["vehicles_paused_by_operator"] == [1], 5)
        sent = c["command.target"], c["command.target_resent"]
        goal = _send_goto(gcs, kind, goal, sitl.rover.origin)   # the operator's last word stands
        assert wait_until(lambda: math.dist(sitl.state().believed[:2], goal) < 0.02, 15), sitl.state()
        t0 = time.monotonic()
        while time.monotonic() - t0 < STANDS:
            assert (c["command.target"], c["command.target_resent"]) == sent
            time.sleep(0.05)
        assert math.dist(sitl.state().believed[:2], goal) < 0.02 and sitl.state().mode == GUIDED


def test_the_services_own_targets_reported_back_are_never_an_operator(tmp_path):
    """A whole mission with the destination reported at 10 Hz (each of the service's
    targets seen many times, the previous one after the next was sent), then a resume
    after a takeover while the vehicle still reports the operator's destination."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=40, candidates=36, journal=str(tmp_path / "j.db"))
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=5, lockstep=False,
                                                         params=(("SR0_EXT_STAT", 10),)), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs, c = svc.core.vehicles[1], svc.core.counters
            assert wait_until(lambda: vs.steps >= 20, 60), "the mission did not go on"
            assert c["mavlink.POSITION_TARGET_GLOBAL_INT"] >= 10, dict(c)
            assert vs.control == "service" and c["vehicle.paused_by_operator"] == 0, vs.control_reason
            # an operator takes it (its RTL shows in the heartbeat), then sends it back to GUIDED
            # with a destination of its own, and hands it back
            with sitl._lock:   # the rover's own thread drives it too
                sitl.rover.set_mode(RTL)
            assert wait_until(lambda: vs.control == "paused-by-operator", 5)
            here = sitl.state().believed
            goal = (here[0] + 0.2, here[1])
            with sitl._lock:
                sitl.rover.set_mode(GUIDED)
                assert sitl.rover._guided_goto(np.array(goal), time.monotonic())
            assert wait_until(lambda: math.dist(sitl.state().believed[:2], goal) < 0.02, 10), sitl.state()
            reply = query_json(pair.b, keys.service_queryable("robustloc", "mission"),
                               {"command": "resume", "vehicle": 1})
            assert reply["ok"], reply
            assert wait_until(lambda: svc.core.mission == "completed", 60), (svc.core.mission, vs.steps)
            assert c["vehicle.paused_by_operator"] == 1 and vs.control == "service", vs.control_reason
    finally:
        pair.b.close()
        pair.a.close()


def test_a_mission_upload_from_a_station_is_not_a_takeover_but_an_unasked_item_is(tmp_path):
    """What the vehicle sends, through the pymavlink codec: an accepted MISSION_ACK after its
    MISSION_REQUEST_INTs to that station ends an upload; a fence upload's is another
    mission type; one with nothing asked first answers a guided waypoint."""
    from test_faults_reboot import Rovers

    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        core, vs, mav = rig.core, rig.core.vehicles[1], rig.mav[1]
        for _ in range(3):
            rig.step(1)
        assert vs.control == "service"
        for seq in range(3):
            rig.msg(1, mav.mission_request_int_encode(255, 190, seq, M.MAV_MISSION_TYPE_MISSION))
        rig.msg(1, mav.mission_ack_encode(255, 190, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION))
        rig.msg(1, mav.mission_ack_encode(255, 190, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_FENCE))
        rig.msg(1, mav.mission_ack_encode(255, 190, M.MAV_MISSION_ERROR, M.MAV_MISSION_TYPE_MISSION))
        assert vs.control == "service" and core.counters["mavlink.mission_ack_for_other"] == 1
        rig.step(1)
        rig.msg(1, mav.mission_ack_encode(255, 190, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION))
        assert vs.control == "paused-by-operator" and "system 255" in vs.control_reason
    finally:
        rig.journal.close()


def test_with_target_reports_off_a_fly_to_here_over_the_stations_own_link_goes_unseen(tmp_path):
    """``target_reports = false`` (a Rover with object avoidance reports its detour point):
    over the station's own link neither a position target nor a guided waypoint pauses the
    vehicle, as the docs say (the control against the test above): Rover answers the waypoint
    on the station's link only, so the service hears no MISSION_ACK. Behind MAVProxy it does
    (tests/test_sim_mission.py)."""
    with station_beside_the_service(tmp_path, target_reports=False) as (svc, sitl, gcs, _pair):
        vs, c = svc.core.vehicles[1], svc.core.counters
        here = sitl.state().believed
        goal = (here[0] + 0.5, here[1])
        for kind in ("local", "mission-item", "mission-item"):
            _send_goto(gcs, kind, goal, sitl.rover.origin)
            assert not wait_until(lambda: vs.control == "paused-by-operator", 1.0), vs.control_reason
        # the rover took the waypoints (its ack to the station says so) and the service heard none of it
        acks = []
        while (m := gcs.recv_match(type="MISSION_ACK", blocking=True, timeout=0.5)) is not None:
            acks.append(m)
        assert any(a.type == M.MAV_MISSION_ACCEPTED and a.target_system == 255 for a in acks), acks
        assert c["mavlink.mission_ack_for_other"] == 0 and vs.control == "service", dict(c)


@pytest.mark.parametrize("then", ["own", "other", "none"])
def test_an_unasked_mission_ack_while_the_vehicle_reports_its_destination_is_judged_by_the_next_report(
        tmp_path, then):
    """An accepted MISSION_ACK with no MISSION_REQUEST before it answers a guided waypoint or a
    clear of the plan (``wp clear``). While the vehicle reports its destination, no target
    goes until its next report: the service's own destination is a clear (no takeover, the
    mission goes on), another one the operator's guided waypoint, and none within
    ``heartbeat_timeout`` s a takeover too (the human wins where it is not known)."""
    from test_faults_reboot import Rovers

    rig = Rovers(tmp_path, vehicles=(1,))
    try:
        core, vs, mav = rig.core, rig.core.vehicles[1], rig.mav[1]
        for _ in range(3):
            rig.step(1)
            rig.report(1)
        targets = lambda: rig.sent_to(1).count("SET_POSITION_TARGET_LOCAL_NED")  # noqa: E731
        rig.msg(1, mav.mission_ack_encode(255, 190, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION))
        assert vs.control == "service" and core.counters["vehicle.mission_ack_unexplained"] == 1
        sent = targets()
        rig.step(1)   # its bearing completes the step; the next target waits for the report
        assert targets() == sent
        if then == "own":
            rig.report(1)
            assert vs.control == "service" and core.counters["vehicle.mission_ack_no_waypoint"] == 1
            assert targets() == sent + 1   # the target held back goes now
            last = [m for v, m in rig.out.sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"][-1]
            rig.pos[1] = (float(last.x), float(last.y))   # it drives there: the mission goes on
            rig.step(1)
            assert targets() == sent + 2 and vs.control == "service"
        elif then == "other":
            x, y = rig.pos[1]
            rig.msg(1, mav.position_target_local_ned_encode(rig.t_ms[1], 1, 3580, x + 1.0, y, 0, 0, 0, 0, 0, 0, 0,
                                                            0, 0))
            assert vs.control == "paused-by-operator"
            assert vs.control_reason.startswith("system 255 gave it a guided waypoint (MISSION_ACK accepted): it "
                                                "reports a guided target"), vs.control_reason
        else:
            rig.now += rig.config.heartbeat_timeout / 2
            rig.heartbeat(1)
            rig.core.tick(rig.now)
            assert vs.control == "service" and targets() == sent
            rig.now += rig.config.heartbeat_timeout / 2 + 0.1
            rig.heartbeat(1)
            rig.core.tick(rig.now)
            assert vs.control == "paused-by-operator" and "no destination reported since" in vs.control_reason
        if then != "own":
            assert targets() == sent and "vehicle.mission_ack_no_waypoint" not in core.counters
    finally:
        rig.journal.close()
