"""What else a human at a ground station does beside the service, each on the station's own
UDP link to the SITL rover (the service, on the rover's Zenoh link, hears only what the
rover sends on every link), and the service yields and journals it (docs/ardupilot.md, who
commands the vehicle; docs/reliability.md#a-ground-station-on-its-own-link):

- a mode flip faster than the heartbeat: MANUAL then GUIDED in one datagram. Rover pushes one
  heartbeat for both (it says GUIDED) and enters GUIDED stopped with no destination, so the
  only sign is that the destination it reported, the service's, is no longer reported.
"""

from __future__ import annotations

import threading

from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import wait_until
from robustloc.bridges.autopilot import GUIDED, MANUAL
from robustloc.bridges.mavlink_link import MavlinkLink
from test_operator_direct_link import station_beside_the_service
from test_qgc_station import _journaled, _stands


def _set_mode_long(gcs, mode: int) -> bytes:
    """MAV_CMD_DO_SET_MODE as a COMMAND_LONG (QGroundControl, Mission Planner's mode buttons), packed."""
    return gcs.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode,
                                       0, 0, 0, 0, 0).pack(gcs.mav)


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
            gcs.write(_set_mode_long(gcs, MANUAL) + _set_mode_long(gcs, GUIDED))
            acks = [gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=10) for _ in range(2)]
            assert [a.result for a in acks if a is not None] == [M.MAV_RESULT_ACCEPTED] * 2, acks
            assert wait_until(lambda: vs.control == "paused-by-operator", 15), \
                (vs.control, [kv for kv in sorted(c.items()) if kv[0].startswith(("vehicle", "mavlink.POS", "command"))])
            assert "no destination" in vs.control_reason, vs.control_reason
            assert wire.since(seen) and MANUAL not in wire.since(seen), wire.since(seen)
            _journaled(svc, "paused-by-operator")
            _stands(svc, lambda: sitl.state().mode == GUIDED and not sitl.state().moving)
        finally:
            wire.link.close()
