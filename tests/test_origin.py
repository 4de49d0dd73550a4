"""The map's origin from MAVLink GPS_GLOBAL_ORIGIN, over real sockets.

- The SITL announces its EKF origin (SIM_OPOS_LAT/LNG/ALT, ArduPilot SITL's start location)
  as ArduPilot does once the origin is set: HOME_POSITION and GPS_GLOBAL_ORIGIN at boot,
  and GPS_GLOBAL_ORIGIN again on MAV_CMD_REQUEST_MESSAGE 49 (a pymavlink client on UDP).
- The service, started after that announcement went by, asks for it (the SITL on UDP, the
  UDP bridge into Zenoh), and reports it per vehicle in ``service/state``.
- Over a mission the estimate carries the origin, and the Foxglove view's LocationFix goes
  through it; ``--foxglove-home`` overrides it."""

from __future__ import annotations

import math

import pytest
from conftest import free_port, open_zenoh_pair, query_json, wait_until
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M
from test_service import PAPER, Mission

from robustloc.bridges import keys
from robustloc.bridges.geodesy import local_to_geodetic
from robustloc.bridges.router import UdpRouter
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.sitl import SitlConfig, SitlVehicle

#: somewhere that is not the SITL's default (CMAC): the origin can only come from the vehicle
ORIGIN = (48.8583701, 2.2944813, 35.0)
OPOS = (("SIM_OPOS_LAT", ORIGIN[0]), ("SIM_OPOS_LNG", ORIGIN[1]), ("SIM_OPOS_ALT", ORIGIN[2]))


def _wire_origin(origin) -> tuple[float, float, float]:
    """The origin as GPS_GLOBAL_ORIGIN carries it (degE7, mm), read back."""
    return round(origin[0] * 1e7) * 1e-7, round(origin[1] * 1e7) * 1e-7, round(origin[2] * 1000) / 1000


def _recv(conn, kind: str, timeout: float = 20.0):
    return conn.recv_match(type=kind, blocking=True, timeout=timeout)


def test_sitl_announces_its_ekf_origin_at_boot_and_on_request_over_udp():
    port = free_port("udp")
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                     dialect="ardupilotmega")
    sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=1, udp=(f"udpout:127.0.0.1:{port}",), params=OPOS))
    try:
        sim.start()
        announced = {}
        while len(announced) < 2:   # HOME_POSITION and GPS_GLOBAL_ORIGIN, once each, unrequested
            msg = gcs.recv_match(type=["HOME_POSITION", "GPS_GLOBAL_ORIGIN"], blocking=True, timeout=20)
            assert msg is not None, f"only {sorted(announced)} at boot"
            announced[msg.get_type()] = msg
        boot, home = announced["GPS_GLOBAL_ORIGIN"], announced["HOME_POSITION"]
        assert (boot.latitude, boot.longitude, boot.altitude) == (
            round(ORIGIN[0] * 1e7), round(ORIGIN[1] * 1e7), round(ORIGIN[2] * 1000))
        assert (home.latitude, home.longitude) == (boot.latitude, boot.longitude)
        # the rover starts at LOCAL_NED (0, 0): its GLOBAL_POSITION_INT is the origin
        pos = _recv(gcs, "GLOBAL_POSITION_INT")
        assert pos is not None and (pos.lat, pos.lon) == (boot.latitude, boot.longitude)
        # MAV_CMD_REQUEST_MESSAGE 49: acked, then the message once more
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                                  0, 0, 0, 0, 0, 0)
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=20,
                             condition=f"COMMAND_ACK.command=={M.MAV_CMD_REQUEST_MESSAGE}")
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        again = _recv(gcs, "GPS_GLOBAL_ORIGIN")
        assert again is not None and (again.latitude, again.longitude, again.altitude) == \
            (boot.latitude, boot.longitude, boot.altitude)
    finally:
        sim.stop()
        gcs.close()


def test_service_started_after_the_announcement_requests_the_origin_through_the_udp_bridge(tmp_path):
    port = free_port("udp")
    pair = open_zenoh_pair()
    sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=2, udp=(f"udpout:127.0.0.1:{port}",), params=OPOS))
    bridge = UdpRouter(pair.b, 1, f"udpin:127.0.0.1:{port}", endpoint_role="vehicle")
    heartbeats = []
    sub = pair.a.declare_subscriber(keys.mavlink_out("robustloc", 1), lambda s: heartbeats.append(1))
    try:
        with bridge:
            sim.start()
            # the vehicle is up and its boot announcement has gone by before the service listens
            assert wait_until(lambda: len(heartbeats) > 10, 20), "no MAVLink through the bridge"
            config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
            with Service(config, session=pair.a):
                state_key = keys.service_queryable("robustloc", "state")

                def origin():
                    return query_json(pair.b, state_key)["vehicles"]["1"]["origin"]
                assert wait_until(origin, 30, 0.2), query_json(pair.b, state_key)["vehicles"]["1"]
                state = query_json(pair.b, state_key)
            sim.stop()
    finally:
        sub.undeclare()
        sim.stop()
        pair.b.close()
        pair.a.close()
    assert state["counters"]["command.request_origin"] >= 1
    assert state["counters"]["vehicle.request_message_accepted"] >= 1
    assert state["vehicles"]["1"]["origin"] == pytest.approx(_wire_origin(ORIGIN), abs=1e-9)


def test_estimates_carry_the_origin_and_the_view_maps_through_it_unless_overridden(tmp_path):
    pytest.importorskip("foxglove")
    from test_foxglove import WsClient

    from robustloc.service import foxglove as fx

    m = Mission(tmp_path, steps=3)
    m.sims = [SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=3, lockstep=True, params=OPOS), session=m.pair.b)]
    override = (-12.5, 130.8, 10.0)
    views = [fx.FoxgloveView(0), fx.FoxgloveView(0, home=override)]
    clients = []
    try:
        with views[0], views[1], Service(m.config, session=m.pair.a) as svc:
            for view in views:
                svc.add_listener(view.publish)
                clients.append(WsClient(view.port))
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(m.estimates) >= 3, 10)
            last = m.estimates[-1]
            fix = fx.vehicle_topic(1, "fix")

            def fixed(client, home):   # the latest fix is the last pose through ``home``
                got = client.latest(fix)
                want = local_to_geodetic(last.poses[1][0], last.poses[1][1], home[0], home[1])
                return got is not None and math.isclose(got["latitude"], want[0], abs_tol=1e-12) and \
                    math.isclose(got["longitude"], want[1], abs_tol=1e-12)
            assert wait_until(lambda: fixed(clients[0], last.origin), 15), clients[0].latest(fix)
            assert wait_until(lambda: fixed(clients[1], override), 15), clients[1].latest(fix)
        m.stop_sims()
    finally:
        for c in clients:
            c.close()
        m.close()
    assert last.origin == pytest.approx(_wire_origin(ORIGIN), abs=1e-9)
    assert all(e.origin == last.origin for e in m.estimates)   # known before the first estimate
    assert clients[0].latest(fix)["altitude"] == pytest.approx(ORIGIN[2])
    logs = [msg["message"] for _t, msg in clients[0].messages[fx.LOG]]
    assert any(line.startswith("map origin: the vehicles' EKF origin 48.8583701") for line in logs), logs
    assert views[0].home == last.origin and views[1].home == override


def test_vehicles_with_ekf_origins_apart_are_reported(tmp_path):
    """Each vehicle's LOCAL_POSITION_NED is about its own EKF origin: two origins 11 m apart
    would mix two frames in one estimate, so the service warns and counts it."""
    m = Mission(tmp_path, steps=2, vehicles=(1, 2))
    apart = (("SIM_OPOS_LAT", ORIGIN[0] + 1e-4), ("SIM_OPOS_LNG", ORIGIN[1]), ("SIM_OPOS_ALT", ORIGIN[2]))
    m.sims = [SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=4, lockstep=True, params=OPOS), session=m.pair.b),
              SitlVehicle(PAPER.with_(start=(0.3, -0.2)), SitlConfig(vehicle=2, seed=5, lockstep=True, params=apart),
                          session=m.pair.b)]
    state_key = keys.service_queryable("robustloc", "state")
    try:
        with Service(m.config, session=m.pair.a):
            m.start_sims()

            def counted():
                state = query_json(m.pair.b, state_key)
                both = all(state["vehicles"][v]["origin"] for v in ("1", "2"))
                return both and state["counters"].get("vehicle.origin_mismatch", 0) >= 1
            assert wait_until(counted, 30, 0.2), query_json(m.pair.b, state_key)["counters"]
        m.stop_sims()
    finally:
        m.close()


# ------------------------------------------------------------------ in process: the latch, the acks

def _core(tmp_path, vehicles=(1, 2)):
    from test_fuzz_service import FakeOutputs

    from robustloc.service.core import ServiceCore
    from robustloc.service.journal import Journal

    config = ServiceConfig(vehicles=vehicles, journal=str(tmp_path / "j.db"), autostart=False)
    journal = Journal(config.journal)
    return ServiceCore(config, journal, FakeOutputs(), clock=lambda: 10.0), journal


def _mav(v: int):
    return M.MAVLink(None, srcSystem=v, srcComponent=M.MAV_COMP_ID_AUTOPILOT1)


def _send(core, v: int, encode, now: float = 10.0) -> None:
    """``encode(mav)``'s message from vehicle ``v`` as the service gets it: packed by
    pymavlink's codec and parsed back."""
    mav = _mav(v)
    core.handle_mavlink(v, mav.decode(bytearray(encode(mav).pack(mav))), now)


def _origin(core, v: int, lat: float, lon: float, alt: float = 35.0) -> None:
    _send(core, v, lambda m: m.gps_global_origin_encode(round(lat * 1e7), round(lon * 1e7), round(alt * 1e3)))


def test_the_world_origin_is_the_first_accepted_and_stays(tmp_path):
    """Vehicle 2 reports first, vehicle 1 later and elsewhere: the world origin stays vehicle
    2's (the mismatch warned about and counted); zeros are no origin; a rebooted vehicle's
    new EKF origin moves nothing."""
    core, journal = _core(tmp_path)
    try:
        _origin(core, 1, 0.0, 0.0)                    # "no origin yet": not latched
        assert core.world_origin() is None and core.counters["vehicle.origin_zero"] == 1
        assert core.vehicles[1].origin is None
        _origin(core, 2, *ORIGIN)
        first = _wire_origin(ORIGIN)
        assert core.world_origin() == pytest.approx(first, abs=1e-9)
        elsewhere = local_to_geodetic(11.0, 0.0, ORIGIN[0], ORIGIN[1])
        _origin(core, 1, elsewhere[0], elsewhere[1])
        assert core.world_origin() == pytest.approx(first, abs=1e-9)     # no flip to vehicle 1's
        assert core.counters["vehicle.origin_mismatch"] == 1
        assert core.vehicles[1].origin[0] == pytest.approx(elsewhere[0], abs=1e-7)   # reported per vehicle
        _origin(core, 1, elsewhere[0], elsewhere[1])                     # the same again: nothing new
        assert core.counters["vehicle.origin_mismatch"] == 1
        vs2 = core.vehicles[2]
        core.reboot_watch.rebooted(vs2, 0.5, 10.0)
        moved = local_to_geodetic(0.0, 30.0, ORIGIN[0], ORIGIN[1])
        _origin(core, 2, moved[0], moved[1])                             # its EKF's new origin
        assert core.counters["vehicle.origin_after_reboot"] == 1
        assert vs2.origin == pytest.approx(first, abs=1e-9)
        assert core.world_origin() == pytest.approx(first, abs=1e-9)
    finally:
        journal.close()


def test_only_the_services_own_origin_request_acks_count_as_its_own(tmp_path):
    core, journal = _core(tmp_path, vehicles=(1,))
    try:
        _send(core, 1, lambda m: m.heartbeat_encode(10, 3, 1, 4, 4))    # HOLD, disarmed (armed there it is an operator's)
        _send(core, 1, lambda m: m.local_position_ned_encode(1000, 0.0, 0.0, 0, 0, 0, 0))
        # a ground station's request acked before the service asked: an ack like any other
        _send(core, 1, lambda m: m.command_ack_encode(M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_DENIED))
        assert core.counters["vehicle.request_message_refused"] == 0
        assert "refused command 512" in core.rejections[-1].reason
        _send(core, 1, lambda m: m.command_ack_encode(M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_ACCEPTED))
        assert core.counters["vehicle.request_message_accepted"] == 0
        core.tick(10.0 + 2 * core.config.command_retry)
        asked = [m for _v, m in core.out.sent if m.get_type() == "COMMAND_LONG"
                 and m.command == M.MAV_CMD_REQUEST_MESSAGE]
        assert len(asked) == 1 and asked[0].param1 == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
        assert core.counters["command.request_origin"] == 1
        n = len(core.rejections)
        _send(core, 1, lambda m: m.command_ack_encode(M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_DENIED))
        assert core.counters["vehicle.request_message_refused"] == 1         # the answer to ours
        assert len(core.rejections) == n + 1 and "GPS_GLOBAL_ORIGIN" in core.rejections[-1].reason
        _send(core, 1, lambda m: m.command_ack_encode(M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_DENIED))
        assert core.counters["vehicle.request_message_refused"] == 1         # answered already: not ours
        assert "refused command 512" in core.rejections[-1].reason
    finally:
        journal.close()


# ------------------------------------------------------------------ across a restart: journaled, restored, republished

def _origin_rows(journal) -> list[dict]:
    import json
    import sqlite3
    with sqlite3.connect(journal) as db:
        return [json.loads(p) for (p,) in db.execute("SELECT payload FROM events WHERE kind='origin' ORDER BY seq")]


def test_a_restarted_service_publishes_its_restored_estimate_with_the_journaled_origin(tmp_path):
    """A completed mission's service is restarted on its SQLite journal, the rover (SITL over
    Zenoh, its clock going on) still up: the restored estimate carries the origin the journal
    holds, before the rover is heard again. On a copy of the journal without its ``origin``
    event (a journal of an older version) the restored estimate has none; the service learns it
    from the rover (asking for it) and publishes the estimate again through it, though the
    completed mission takes no step."""
    import shutil
    import sqlite3

    m = Mission(tmp_path, steps=2)
    m.sims = [SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=6, lockstep=False, params=OPOS), session=m.pair.b)]
    old = tmp_path / "old.db"
    est_key = keys.estimate("robustloc")
    state_key = keys.service_queryable("robustloc", "state")
    wire = _wire_origin(ORIGIN)
    try:
        m.start_sims()
        with Service(m.config, session=m.pair.a) as svc:
            assert svc.wait(timeout=90), "mission did not complete"
            assert wait_until(lambda: m.estimates and m.estimates[-1].origin is not None, 10)
        rows = _origin_rows(m.config.journal)
        assert len(rows) == 1 and rows[0]["vehicle"] == 1 and rows[0]["origin"] == pytest.approx(wire, abs=1e-9)
        shutil.copy(m.config.journal, old)
        with sqlite3.connect(old) as db:
            db.execute("DELETE FROM events WHERE kind='origin'")

        before = len(m.estimates)
        with Service(m.config, session=m.pair.a):
            assert wait_until(lambda: len(m.estimates) > before, 10), "no restored estimate"
            restored = m.estimates[before]
            got = query_json(m.pair.b, est_key)
        assert restored.origin == pytest.approx(wire, abs=1e-9)
        assert got["origin"] == pytest.approx(list(wire), abs=1e-9)
        assert len(_origin_rows(m.config.journal)) == 1   # restored, not journaled again

        before = len(m.estimates)
        with Service(m.config.with_changes({"journal": str(old)}), session=m.pair.a) as svc:
            assert wait_until(lambda: len(m.estimates) > before, 10), "no restored estimate"
            assert m.estimates[before].origin is None
            assert wait_until(lambda: m.estimates[-1].origin is not None, 30), query_json(m.pair.b, state_key)
            state = query_json(m.pair.b, state_key)
            steps = svc.core.state()["mission"]["steps"]
        m.stop_sims()
    finally:
        m.stop_sims()
        m.close()
    assert m.estimates[-1].origin == pytest.approx(wire, abs=1e-9)
    assert state["mission"]["state"] == "completed" and steps == {1: 2}
    assert m.estimates[-1].poses == m.estimates[before].poses   # the same estimate, now mapped
    assert state["counters"]["command.request_origin"] >= 1
    rows = _origin_rows(old)
    assert len(rows) == 1 and rows[0]["origin"] == pytest.approx(wire, abs=1e-9)   # journaled when learnt


def test_a_restored_origin_stays_the_world_frames_and_another_reported_is_counted(tmp_path):
    """Over a real SQLite journal: the first accepted origin is journaled and a new core on the
    journal restores it; the vehicle reporting another one then (its EKF origin moved while the
    service was down) is counted and warned about, the journal's frame kept; an unreadable
    journaled origin is refused and counted, and the origin learnt again."""
    core, journal = _core(tmp_path)
    _origin(core, 2, *ORIGIN)
    journal.close()
    core, journal = _core(tmp_path)
    try:
        first = _wire_origin(ORIGIN)
        assert core.world_origin() == pytest.approx(first, abs=1e-9) and core.world_origin_from == 2
        assert core.vehicles[2].origin is None            # not heard from since the restart
        elsewhere = local_to_geodetic(30.0, 0.0, ORIGIN[0], ORIGIN[1])
        _origin(core, 2, elsewhere[0], elsewhere[1])
        assert core.counters["vehicle.origin_mismatch"] == 1
        assert core.world_origin() == pytest.approx(first, abs=1e-9)
        assert len(list(journal.events(("origin",)))) == 1
        journal.append("origin", {"origin": ["north", 0, 0], "vehicle": 1}, vehicle=1)
    finally:
        journal.close()
    import sqlite3
    with sqlite3.connect(tmp_path / "j.db") as db:
        db.execute("DELETE FROM events WHERE kind='origin' AND vehicle=2")
    core, journal = _core(tmp_path)
    try:
        assert core.world_origin() is None and core.counters["restore.origin_refused"] == 1
        _origin(core, 1, *ORIGIN)
        assert core.world_origin() == pytest.approx(first, abs=1e-9)
    finally:
        journal.close()
