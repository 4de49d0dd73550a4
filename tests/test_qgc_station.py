"""A ground station that does what QGroundControl does with an ArduPilot Rover, on the
rover's own UDP link beside the service (the service hears only what the rover sends on
every link): system 255, component 190, a MAV_TYPE_GCS heartbeat at 1 Hz; "Go to location"
as APMFirmwarePlugin::guidedModeGotoLocation sends it (COMMAND_INT MAV_CMD_DO_REPOSITION,
MAV_FRAME_GLOBAL, param1 -1, param2 MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, param4 NaN, the
altitude AMSL); a mode from its menu as Vehicle::setFlightMode (COMMAND_LONG
MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and the custom mode); arming as
Vehicle::setArmed (COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM). The human wins each time,
and the vehicle is the service's again only at ``{"command": "resume", "vehicle": 1}``
(docs/ardupilot.md, who commands the vehicle)."""

from __future__ import annotations

import contextlib
import math
import threading
import time

from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import open_zenoh_pair, query_json, wait_until
from robustloc.bridges import keys
from robustloc.bridges.autopilot import GUIDED, HOLD
from robustloc.bridges.geodesy import local_to_geodetic
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle
from test_operator_direct_link import station_beside_the_service

STANDS = 3.0   # s the operator's choice must stand: past the arrival timeout and three command retries


class QgcStation:
    """The station's side: its heartbeat thread, and each command as QGroundControl builds it,
    encoded by ``mav`` and sent by ``send`` (a pymavlink connection's, or a Zenoh link's)."""

    def __init__(self, mav, send, origin, acks=None) -> None:
        self.mav, self._send, self.origin, self._acks = mav, send, origin, acks
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()

    def send(self, msg) -> None:
        with self._lock:
            self._send(msg)

    def _beat(self) -> None:
        while not self._stop.is_set():   # QGC: MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, MAV_MODE_MANUAL_ARMED, 0, ACTIVE
            self.send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, M.MAV_MODE_MANUAL_ARMED, 0,
                                                M.MAV_STATE_ACTIVE))
            self._stop.wait(1.0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def go_to(self, goal) -> None:
        """QGC's "Go to location" at ``goal`` (m, LOCAL_NED)."""
        lat, lon = local_to_geodetic(goal[0], goal[1], self.origin[0], self.origin[1])
        self.send(self.mav.command_int_encode(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_DO_REPOSITION, 0, 0, -1.0,
                                              M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0.0, math.nan,
                                              int(round(lat * 1e7)), int(round(lon * 1e7)), self.origin[2]))

    def set_mode(self, mode: int) -> None:
        self.send(self.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               int(mode), 0, 0, 0, 0, 0))

    def arm(self, armed: bool) -> None:
        self.send(self.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0 if armed else 0.0,
                                               0, 0, 0, 0, 0, 0))

    def ack(self, command: int, timeout: float = 10.0):
        return self._acks.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout,
                                     condition=f"COMMAND_ACK.command=={command} and COMMAND_ACK.target_system==255")


@contextlib.contextmanager
def qgc_beside_the_service(tmp_path, **config):
    with station_beside_the_service(tmp_path, station=255, **config) as (svc, sitl, gcs, pair):
        qgc = QgcStation(gcs.mav, gcs.mav.send, sitl.rover.origin, acks=gcs)
        try:
            yield svc, sitl, qgc, pair
        finally:
            qgc.close()


def _accepted(qgc, command: int) -> None:
    """The rover's COMMAND_ACK of QGC's ``command``: ACCEPTED."""
    ack = qgc.ack(command)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, ack


def _journaled(svc, control: str) -> None:
    """The vehicle's latest control event in the journal (a real SQLite file) is ``control``,
    within 5 s (the journal's writer may still be at it)."""
    def latest():
        events = [e.payload for e in svc.journal.events(("control",)) if e.payload.get("vehicle") == 1]
        return events[-1] if events else None
    assert wait_until(lambda: (latest() or {}).get("control") == control, 5), latest()


def _stands(svc, check) -> None:
    """Nothing sent by the service for STANDS s while ``check()`` holds."""
    c = svc.core.counters
    sent = c["command.target"], c["command.target_resent"], c["command.set_mode"], c["command.arm"]
    t0 = time.monotonic()
    while time.monotonic() - t0 < STANDS:
        assert (c["command.target"], c["command.target_resent"], c["command.set_mode"], c["command.arm"]) == sent
        assert check()
        time.sleep(0.05)


def _resumed(svc, pair) -> None:
    """``{"command": "resume", "vehicle": 1}`` on the mission key: accepted, and the mission
    goes on (two more steps, the service's vehicle again)."""
    vs = svc.core.vehicles[1]
    reply = query_json(pair.b, keys.service_queryable("robustloc", "mission"), {"command": "resume", "vehicle": 1})
    assert reply["ok"], reply
    steps = vs.steps
    assert wait_until(lambda: vs.steps >= steps + 2, 30), "the mission did not go on"
    assert vs.control == "service"


def test_qgc_go_to_location_while_the_service_drives_pauses_it_and_stands(tmp_path):
    with qgc_beside_the_service(tmp_path, max_steps=400) as (svc, sitl, qgc, pair):
        vs = svc.core.vehicles[1]
        here = sitl.state().believed
        goal = (here[0] + 0.5, here[1] - 0.2)
        deadline = time.monotonic() + 20
        while vs.control != "paused-by-operator" and time.monotonic() < deadline:
            qgc.go_to(goal)
            _accepted(qgc, M.MAV_CMD_DO_REPOSITION)
            wait_until(lambda: vs.control == "paused-by-operator", 1.0)
        assert vs.control == "paused-by-operator", "QGC's go-to was not seen"
        assert "reports a guided target" in vs.control_reason, vs.control_reason
        qgc.go_to(goal)   # one of the service's targets may have crossed it: QGC's next click stands
        assert wait_until(lambda: math.dist(sitl.state().believed[:2], goal) < 0.02, 15), sitl.state()
        _stands(svc, lambda: math.dist(sitl.state().believed[:2], goal) < 0.02 and sitl.state().mode == GUIDED)
        _journaled(svc, "paused-by-operator")
        health = keys.service_queryable("robustloc", "health")
        assert wait_until(lambda: query_json(pair.b, health)["vehicles_paused_by_operator"] == [1], 5)


def _paused_by(svc, qgc, command: int, stands) -> None:
    """QGC's ``command`` accepted by the rover, the vehicle paused by its operator and the
    pause journaled, then the operator's choice (``stands``) standing with nothing from the service."""
    vs = svc.core.vehicles[1]
    _accepted(qgc, command)
    assert wait_until(lambda: vs.control == "paused-by-operator", 5), vs.control
    _journaled(svc, "paused-by-operator")
    _stands(svc, stands)


def test_qgc_hold_then_go_to_location_from_hold_stays_the_operators_until_resume(tmp_path):
    with qgc_beside_the_service(tmp_path, max_steps=400) as (svc, sitl, qgc, pair):
        vs = svc.core.vehicles[1]
        qgc.set_mode(HOLD)
        _paused_by(svc, qgc, M.MAV_CMD_DO_SET_MODE, lambda: sitl.state().mode == HOLD)
        # "Go to location" from HOLD: QGC's CHANGE_MODE flag puts the rover in GUIDED first
        here = sitl.state().believed
        goal = (here[0] - 0.3, here[1] + 0.4)
        qgc.go_to(goal)
        _accepted(qgc, M.MAV_CMD_DO_REPOSITION)
        assert wait_until(lambda: math.dist(sitl.state().believed[:2], goal) < 0.02, 15), sitl.state()
        assert sitl.state().mode == GUIDED
        _stands(svc, lambda: math.dist(sitl.state().believed[:2], goal) < 0.02 and vs.control == "paused-by-operator")
        _resumed(svc, pair)
        _journaled(svc, "service")


def test_qgc_disarm_pauses_and_its_arm_does_not_hand_back(tmp_path):
    with qgc_beside_the_service(tmp_path, max_steps=400) as (svc, sitl, qgc, pair):
        vs = svc.core.vehicles[1]
        qgc.arm(False)
        _paused_by(svc, qgc, M.MAV_CMD_COMPONENT_ARM_DISARM, lambda: not sitl.state().armed)
        qgc.arm(True)   # the operator arms it again: still the operator's
        _accepted(qgc, M.MAV_CMD_COMPONENT_ARM_DISARM)
        assert wait_until(lambda: sitl.state().armed, 5)
        _stands(svc, lambda: sitl.state().armed and vs.control == "paused-by-operator")
        _resumed(svc, pair)


def test_qgc_behind_the_services_zenoh_link_is_heard_and_its_go_to_stands(tmp_path):
    """QGroundControl on the vehicle's Zenoh keys (through ``robustloc bridge udp --endpoint-role
    gcs``, here a session of its own with the same frames): its DO_REPOSITION itself pauses the
    vehicle, the reason naming it; the rover gets there and the service sends nothing after."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=400, candidates=36, journal=str(tmp_path / "j.db"),
                           arrival_timeout=1.0)
    sitl = SitlVehicle(PRESETS["paper-2016"], SitlConfig(vehicle=1, seed=6, lockstep=False), session=pair.b)
    try:
        with Service(config, session=pair.a) as svc, sitl, \
                MavlinkLink(pair.b, 1, side="gcs", source_system=255, source_component=190) as link:
            vs, c = svc.core.vehicles[1], svc.core.counters
            assert wait_until(lambda: vs.steps >= 3, 30), "the mission did not start"

            qgc = QgcStation(link.mav, link.send, sitl.rover.origin)
            try:
                here = sitl.state().believed
                goal = (here[0] + 0.4, here[1] + 0.1)
                qgc.go_to(goal)
                assert wait_until(lambda: vs.control == "paused-by-operator", 5), vs.control
                assert "MAV_CMD_DO_REPOSITION" in vs.control_reason and "255" in vs.control_reason, vs.control_reason
                assert c["mavlink.other_station_command"] >= 1
                qgc.go_to(goal)   # one of the service's targets may have crossed it: the next stands
                assert wait_until(lambda: math.dist(sitl.state().believed[:2], goal) < 0.02, 15), sitl.state()
                _stands(svc, lambda: math.dist(sitl.state().believed[:2], goal) < 0.02)
            finally:
                qgc.close()
    finally:
        pair.b.close()
        pair.a.close()
