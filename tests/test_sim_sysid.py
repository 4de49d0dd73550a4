"""The SITL's MAVLink system id is its SYSID_THISMAV, as ArduPilot's: a default given at
start (``robustloc sim --param SYSID_THISMAV=N``) is the id it boots with, a PARAM_SET of
it takes effect at the next reboot. ``--vehicle`` stays the rover's key and scenario start,
so a rover whose id is not its key's is what a mis-set bridge looks like to the service.
Real SITL, pymavlink over a real UDP socket; the service over real Zenoh."""

from __future__ import annotations

from conftest import free_port, open_zenoh_pair, wait_until, zenoh_config
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M
import zenoh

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
