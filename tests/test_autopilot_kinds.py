"""The service reads and commands ArduPilot Rover's custom modes (GUIDED = 15, HOLD = 4): a
vehicle whose autopilot's heartbeat is another's (PX4, whose custom mode packs main and sub
modes; an ArduPilot Copter, whose 15 is AUTOTUNE and 4 GUIDED) is never commanded, and
health, diagnostics and ``serve``'s waiting line say why. The vehicle over real Zenoh, its
frames through pymavlink's codec; the service as ``serve`` runs it."""

from __future__ import annotations

import threading

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import open_zenoh_pair, query_json, wait_until
from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service

CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class Autopilot:
    """Vehicle 1's autopilot (component 1) over ``session``: a heartbeat (``kind``: type,
    autopilot, base_mode, custom_mode) and a LOCAL_POSITION_NED at 10 Hz; the commands it
    gets are kept."""

    def __init__(self, session, kind: tuple[int, int, int, int]) -> None:
        self.kind = kind
        self.link = MavlinkLink(session, 1, side="vehicle", source_system=1, source_component=1)
        self.commands: list[int] = []
        self.link.add_callback(lambda msg: self.commands.append(msg.get_type()) if msg.get_type() in (
            "COMMAND_LONG", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED") else None)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.link.send(self.link.mav.heartbeat_encode(*self.kind, M.MAV_STATE_STANDBY))
            self.link.send(self.link.mav.local_position_ned_encode(100 * self.sent, 0.0, 0.0, 0, 0, 0, 0))
            self.link.send(self.link.mav.attitude_encode(100 * self.sent, 0, 0, 0.0, 0, 0, 0))
            self.sent += 1
            self._stop.wait(0.1)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.link.close()


PX4_MANUAL = 1 << 16   # PX4: custom_mode = main_mode << 16 | sub_mode << 24, main mode 1 MANUAL


@pytest.mark.parametrize("kind,why", [
    ((M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_PX4, CUSTOM, PX4_MANUAL),
     "autopilot 12 (MAV_AUTOPILOT_PX4), not ArduPilot"),
    ((M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, CUSTOM, 0),
     "type 2 (MAV_TYPE_QUADROTOR), not a rover or a boat"),
])
def test_an_autopilot_that_is_no_ardupilot_rover_is_never_commanded_and_the_service_says_why(tmp_path, kind, why):
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), max_steps=5, candidates=36, journal=str(tmp_path / "j.db"),
                           command_retry=0.2)
    vehicle = None
    try:
        with Service(config, session=pair.a) as svc:
            vehicle = Autopilot(pair.b, kind)
            c = svc.core.counters
            assert wait_until(lambda: c["mavlink.not_rover"] >= 30, 20), dict(c)   # 3 s of its heartbeats
            health = query_json(pair.b, keys.service_queryable("robustloc", "health"))
            state = query_json(pair.b, keys.service_queryable("robustloc", "state"))
            report = svc.waiting_report() or ""
            reasons = [r.reason for r in svc.core.rejections if "HEARTBEAT says" in r.reason]
            commands = list(vehicle.commands)
            counted = {k: n for k, n in c.items() if k.startswith("command.") and n}
            # the same autopilot as an ArduPilot Rover (MANUAL, disarmed): taken, and configured
            vehicle.kind = (M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA, CUSTOM, 0)
            assert wait_until(lambda: "COMMAND_LONG" in vehicle.commands, 10), dict(c)
            assert svc.core.vehicles[1].not_rover is None
    finally:
        if vehicle is not None:
            vehicle.close()
        pair.b.close()
        pair.a.close()
    assert commands == [] and counted == {}, (commands, counted)
    v = state["vehicles"]["1"]
    assert v["link"] == "waiting" and v["mode"] is None and v["not_rover"] == why, v
    assert f"vehicle 1: its autopilot's heartbeat says {why}: not an ArduPilot Rover, nothing sent" in health["reasons"]
    assert health["status"] == "degraded", health
    assert f"(vehicle 1's heartbeat says {why}: the service drives ArduPilot Rovers only)" in report, report
    assert reasons == [f"vehicle 1: its autopilot's HEARTBEAT says {why}: the service reads and commands ArduPilot "
                       "Rover's modes (GUIDED = 15), so it is not taken and nothing is sent to it"], reasons
