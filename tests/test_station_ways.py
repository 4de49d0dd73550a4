"""What else a human at a ground station does beside the service, each on the station's own
UDP link to the SITL rover (the service, on the rover's Zenoh link, hears only what the
rover sends on every link), and the service yields and journals it (docs/ardupilot.md, who
commands the vehicle; docs/reliability.md#a-ground-station-on-its-own-link):

- Mission Planner's ways: the SET_MODE message (Rover acks it as COMMAND_ACK command 11),
  MAV_CMD_DO_SET_MODE as a COMMAND_LONG, a force disarm (param2 21196): each pauses the vehicle
  by its heartbeat; a DO_CHANGE_SPEED in GUIDED is no takeover (the destination is still the
  service's) and the human's speed stands, the service never sets one;
- a mode flip faster than the heartbeat: MANUAL then GUIDED in one datagram. Rover pushes one
  heartbeat for both (it says GUIDED) and enters GUIDED stopped with no destination, so the
  only sign is that the destination it reported, the service's, is no longer reported;
- two stations at once: one takes the vehicle (HOLD), the other puts it back in GUIDED: still
  the operators', nothing sent, until ``{"command": "resume"}``.
"""

from __future__ import annotations

import threading

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import wait_until
from robustloc.bridges.autopilot import GUIDED, HOLD, MANUAL
from robustloc.bridges.mavlink_link import MavlinkLink
from test_operator_direct_link import station_beside_the_service, stations_beside_the_service
from test_qgc_station import _journaled, _resumed, _stands


def _set_mode_long(gcs, mode: int) -> bytes:
    """MAV_CMD_DO_SET_MODE as a COMMAND_LONG (QGroundControl, Mission Planner's mode buttons), packed."""
    return gcs.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode,
                                       0, 0, 0, 0, 0).pack(gcs.mav)


def _drain(gcs) -> None:
    """Read what the station's socket holds, so the rover's answer is not dropped behind it
    (a station that read nothing for seconds has a full receive buffer)."""
    while gcs.recv_match(blocking=False) is not None:
        pass


class ModesOnZenoh:
    """The custom modes of every heartbeat the rover sends on its Zenoh link (the service's)."""

    def __init__(self, session) -> None:
        self.modes: list[int] = []
        self._lock = threading.Lock()
        self.link = MavlinkLink(session, 1, side="gcs", source_system=250, source_component=190)
        self.link.add_callback(self._on)

    def _on(self, msg) -> None:
        if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1:
            with self._lock:
                self.modes.append(msg.custom_mode)

    def since(self, n: int) -> list[int]:
        with self._lock:
            return self.modes[n:]


def test_manual_then_guided_in_one_datagram_the_heartbeat_never_shows_manual_and_the_vehicle_is_paused(tmp_path):
    # a step of 5 s (WP_SPEED 2 mm/s), so the flip comes while the rover drives to the
    # service's target, well before its arrival timeout (10 s, the default)
    with station_beside_the_service(tmp_path, max_steps=400, arrival_timeout=10.0,
                                    params=(("WP_SPEED", 0.002),)) as (svc, sitl, gcs, pair):
        vs, c = svc.core.vehicles[1], svc.core.counters
        wire = ModesOnZenoh(pair.b)
        try:
            reported = lambda: c["mavlink.POSITION_TARGET_GLOBAL_INT"] >= 3 and vs.reports.shown  # noqa: E731
            assert wait_until(lambda: reported() and sitl.state().moving, 30), "no move of the service's reported"
            seen = len(wire.since(0))
            _drain(gcs)
            gcs.write(_set_mode_long(gcs, MANUAL) + _set_mode_long(gcs, GUIDED))
            acks = [gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=10) for _ in range(2)]
            assert [a.result for a in acks if a is not None] == [M.MAV_RESULT_ACCEPTED] * 2, acks
            assert wait_until(lambda: vs.control == "paused-by-operator", 15), \
                (vs.control, [kv for kv in sorted(c.items()) if kv[0].startswith(("vehicle", "command"))])
            # the two handled in one pass (a datagram's messages are, as Rover reads them):
            # no heartbeat shows MANUAL, and the stop of the destination reports tells
            assert wire.since(seen) and MANUAL not in wire.since(seen), wire.since(seen)
            assert "no destination" in vs.control_reason, vs.control_reason
            _journaled(svc, "paused-by-operator")
            _stands(svc, lambda: sitl.state().mode == GUIDED and not sitl.state().moving)
        finally:
            wire.link.close()


def _ack(gcs, command: int, system: int = 255, timeout: float = 10.0):
    return gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout,
                          condition=f"COMMAND_ACK.command=={command} and COMMAND_ACK.target_system=={system}")


# (what Mission Planner sends, the COMMAND_ACK's command, what stands on the rover)
WAYS = {
    "set-mode-message": (lambda gcs: gcs.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD),
                         M.MAVLINK_MSG_ID_SET_MODE, lambda st: st.mode == HOLD),
    "do-set-mode-long": (lambda gcs: gcs.write(_set_mode_long(gcs, MANUAL)), M.MAV_CMD_DO_SET_MODE,
                         lambda st: st.mode == MANUAL),
    "force-disarm": (lambda gcs: gcs.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                                           0, 0, 0, 0, 0),
                     M.MAV_CMD_COMPONENT_ARM_DISARM, lambda st: not st.armed and st.mode == GUIDED),
}


@pytest.mark.parametrize("way", sorted(WAYS))
def test_mission_planners_mode_and_disarm_over_its_own_link_pause_the_vehicle_and_stand(tmp_path, way):
    send, command, holds = WAYS[way]
    with station_beside_the_service(tmp_path, max_steps=400) as (svc, sitl, gcs, _pair):
        vs = svc.core.vehicles[1]
        _drain(gcs)
        send(gcs)
        ack = _ack(gcs, command)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, ack
        assert wait_until(lambda: vs.control == "paused-by-operator", 5), vs.control
        assert "without a command of the service" in vs.control_reason, vs.control_reason
        _journaled(svc, "paused-by-operator")
        _stands(svc, lambda: holds(sitl.state()))


def test_a_speed_change_in_guided_is_no_takeover_and_the_humans_speed_stands(tmp_path):
    """MAV_CMD_DO_CHANGE_SPEED (Mission Planner's speed box, QGC's "change speed") in GUIDED
    with a destination: ACCEPTED, the rover drives the service's targets at that speed
    until a mode is entered again (Mode::set_desired_speed); the service sets no speed of its
    own and changes no mode, so the human's stands, and it is no takeover."""
    with station_beside_the_service(tmp_path, max_steps=400) as (svc, sitl, gcs, _pair):
        vs = svc.core.vehicles[1]
        _drain(gcs)
        gcs.mav.command_long_send(1, 1, M.MAV_CMD_DO_CHANGE_SPEED, 0, 1, 0.05, -1, 0, 0, 0, 0)
        ack = _ack(gcs, M.MAV_CMD_DO_CHANGE_SPEED)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, ack
        steps = vs.steps
        assert wait_until(lambda: vs.steps >= steps + 3, 60), "the mission did not go on"
        assert vs.control == "service" and sitl.rover.speed_override == pytest.approx(0.05), vs.control_reason


def test_two_stations_one_takes_the_other_puts_it_back_in_guided_still_the_operators_until_resume(tmp_path):
    with stations_beside_the_service(tmp_path, (255, 250), max_steps=400) as (svc, sitl, (one, two), pair):
        vs = svc.core.vehicles[1]
        _drain(one)
        _drain(two)
        one.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD,
                                  0, 0, 0, 0, 0)
        ack = _ack(one, M.MAV_CMD_DO_SET_MODE)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, ack
        assert wait_until(lambda: vs.control == "paused-by-operator", 5), vs.control
        assert _ack(two, M.MAV_CMD_DO_SET_MODE, 255, timeout=1.0) is None   # on the asking link only
        _drain(two)
        two.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED,
                                  0, 0, 0, 0, 0)
        ack = _ack(two, M.MAV_CMD_DO_SET_MODE, 250)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, ack
        _stands(svc, lambda: sitl.state().mode == GUIDED and vs.control == "paused-by-operator")
        _journaled(svc, "paused-by-operator")
        _resumed(svc, pair)
        _journaled(svc, "service")
