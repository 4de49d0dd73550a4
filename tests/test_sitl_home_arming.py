"""Two things a ground station meets on connecting to the SITL rover, answered as ArduPilot
Rover answers them, over real UDP through pymavlink and with MAVProxy:

- HOME_POSITION, which QGroundControl asks for on connect: MAV_CMD_GET_HOME_POSITION gets it
  and GPS_GLOBAL_ORIGIN, then ACCEPTED (GCS_Common.cpp handle_command_get_home_position);
  MAV_CMD_SET_MESSAGE_INTERVAL streams it at the interval asked (its MSG_HOME), -1 stops it,
  0 (a default rate) is FAILED: it is in no stream group.
- No arming in RTL or SMART_RTL (Rover/mode.h ``allows_arming``, Rover/AP_Arming.cpp
  ``mode_checks``): "Arm: Mode not armable" (CRITICAL) and FAILED; a forced arm (param2
  2989) goes past it. The service, given a rover disarmed in RTL, asks for GUIDED before it
  arms it, and arms it there.
"""

from __future__ import annotations

import pytest
from conftest import free_port, wait_until
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M
from test_operator import MAVPROXY, _beside_mavproxy, _close, _say

from robustloc.bridges.autopilot import GUIDED, RTL, Mode
from robustloc.bridges.geodesy import local_to_geodetic
from robustloc.service.daemon import Service
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle

PAPER = PRESETS["paper-2016"]


@pytest.fixture
def station():
    """The SITL rover on UDP and a ground station (system 255) on its link: (sitl, station)."""
    port = free_port("udp")
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                     dialect="ardupilotmega")
    sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=3, lockstep=False, udp=(f"udpout:127.0.0.1:{port}",)))
    try:
        sim.start()
        assert gcs.wait_heartbeat(timeout=20)
        yield sim, gcs
    finally:
        sim.stop()
        gcs.close()


def _command(gcs, command: int, *params: float, seen: list | None = None):
    """COMMAND_LONG to the rover; its COMMAND_ACK (None if none came), the messages of
    ``seen``'s types that came before it (as Rover, the replies a handler sends at once
    precede its ack) appended to it."""
    kinds = ["COMMAND_ACK"] + ([] if seen is None else ["HOME_POSITION", "GPS_GLOBAL_ORIGIN", "STATUSTEXT"])
    gcs.mav.command_long_send(1, 1, command, 0, *(list(params) + [0.0] * (7 - len(params))))
    while True:
        msg = gcs.recv_match(type=kinds, blocking=True, timeout=20)
        if msg is None or (msg.get_type() == "COMMAND_ACK" and msg.command == command):
            return msg
        if msg.get_type() != "COMMAND_ACK":
            seen.append(msg)


def test_get_home_position_sends_home_and_the_origin_and_the_interval_streams_it(station):
    sim, gcs = station
    home = local_to_geodetic(*PAPER.start_array[:2], *sim.rover.origin[:2])
    seen: list = []
    ack = _command(gcs, M.MAV_CMD_GET_HOME_POSITION, seen=seen)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED   # was UNSUPPORTED
    got = {m.get_type(): m for m in seen if m.get_type() != "STATUSTEXT"}
    assert sorted(got) == ["GPS_GLOBAL_ORIGIN", "HOME_POSITION"], seen
    h, o = got["HOME_POSITION"], got["GPS_GLOBAL_ORIGIN"]
    assert (h.latitude, h.longitude) == (round(home[0] * 1e7), round(home[1] * 1e7))   # home: the scenario's start
    assert (h.x, h.y) == pytest.approx(tuple(PAPER.start_array[:2]), abs=1e-6)
    assert (o.latitude, o.longitude) == (round(sim.rover.origin[0] * 1e7), round(sim.rover.origin[1] * 1e7))
    # streamed: QGroundControl's SET_MESSAGE_INTERVAL for HOME_POSITION (was FAILED)
    ack = _command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HOME_POSITION, 100_000)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    for _ in range(3):
        msg = gcs.recv_match(type="HOME_POSITION", blocking=True, timeout=20)
        assert msg is not None and (msg.latitude, msg.longitude) == (h.latitude, h.longitude)
    ack = _command(gcs, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    interval = gcs.recv_match(type="MESSAGE_INTERVAL", blocking=True, timeout=20)
    assert interval is not None and (interval.message_id, interval.interval_us) == (M.MAVLINK_MSG_ID_HOME_POSITION,
                                                                                  100_000)
    ack = _command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HOME_POSITION, 0)   # no default rate
    assert ack is not None and ack.result == M.MAV_RESULT_FAILED
    ack = _command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HOME_POSITION, -1)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    assert sim.rover.streams_of(sim.rover.transports[0]).intervals["HOME_POSITION"] == 0


@pytest.mark.parametrize("mode", [RTL, Mode.SMART_RTL])
def test_the_rover_refuses_to_arm_in_rtl_and_smart_rtl_as_rover_does(station, mode):
    sim, gcs = station
    ack = _command(gcs, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    seen: list = []
    ack = _command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, seen=seen)
    assert ack is not None and ack.result == M.MAV_RESULT_FAILED
    words = [(m.severity, m.text) for m in seen if m.get_type() == "STATUSTEXT"]
    assert words == [(M.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable")], words
    assert not sim.state().armed and sim.state().mode == mode
    ack = _command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989)   # forced: past the arming checks
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    assert wait_until(lambda: sim.state().armed, 10)


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_mavproxy_sees_the_refusal_and_the_service_arms_a_rover_left_in_rtl_only_in_guided(tmp_path):
    """The rover boots disarmed in RTL (INITIAL_MODE 11). MAVProxy's ``arm throttle`` there
    is refused with Rover's words; the service, started after, asks for GUIDED first and arms
    the rover in GUIDED: no arm of its own is refused."""
    pair, config, sitl, proc, out = _beside_mavproxy(tmp_path, seed=4, params=(("INITIAL_MODE", RTL),))
    try:
        with sitl:
            assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])
            assert wait_until(lambda: sitl.state().mode == RTL, 10), sitl.state()
            _say(proc, "arm throttle")
            assert out.wait_for("Mode not armable", 30), "\n".join(out.lines[-20:])
            assert not sitl.state().armed
            refused = sum("Mode not armable" in ln for ln in out.lines)
            with Service(config, session=pair.a) as svc:
                assert wait_until(lambda: sitl.state().armed and sitl.state().legs_completed >= 1, 60), \
                    (sitl.state(), svc.core.counters)
                assert sitl.state().mode == GUIDED
                assert svc.core.counters["command.set_mode"] >= 1 and svc.core.counters["command.arm"] >= 1
                assert svc.core.vehicles[1].control == "service", svc.core.vehicles[1].control_reason
            assert sum("Mode not armable" in ln for ln in out.lines) == refused   # none of the service's refused
    finally:
        _close(proc, pair)
