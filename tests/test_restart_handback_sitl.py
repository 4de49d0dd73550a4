"""A hand-back survives a restart of ``robustloc serve`` (SIGKILL, started again on the same
SQLite journal) over the real thing: the SITL rover on Zenoh, a ground station (system 255)
on the rover's own UDP link through pymavlink's codec (tests/test_restart_operator_sitl.py's
rig). In process: tests/test_restart_handback.py."""

from __future__ import annotations

import math
import signal
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import pipe_so_far, query_json, wait_until
from robustloc.bridges import keys
from robustloc.bridges.autopilot import GUIDED
from robustloc.sim.transports import ZenohTransport
from test_restart_operator_sitl import HEALTH, MISSION, _control_events, _driven, _rig

STATE = keys.service_queryable("robustloc", "state")


def _vehicle(session) -> dict:
    vehicles = query_json(session, STATE)["vehicles"]
    return vehicles.get("1", vehicles.get(1, {}))


def _guided_target(sitl):
    with sitl._lock:
        g = sitl.rover.guided_target
    return None if g is None else (float(g[0]), float(g[1]))


@pytest.mark.slow
def test_a_vehicle_handed_back_in_guided_while_its_link_was_lost_is_driven_on_after_a_restart(tmp_path):
    """The station's "fly to here" (its own link) takes the rover: the service sees the
    destination it reports. The service's link to the rover is then cut (the rover's Zenoh
    output stops; the station's UDP link stays), and the rover handed back while it is lost,
    so no target of the service follows. The service is killed and started again, the link
    restored: the rover, GUIDED and armed, reports the operator's destination, handed back
    with it, and the service drives it on from there. Before, the restored service judged
    that report against its targets from before the takeover and paused the rover again."""
    # a step a second: the station's "fly to here" is reported (2 Hz) before the service's next target
    with _rig(tmp_path, sitl_params=(("WP_SPEED", 0.01),)) as (sitl, station, serve, session):
        _driven(sitl, serve)
        # on its way to the service's next target (not at an arrival, where that target is planned)
        assert wait_until(lambda: sitl.state().moving, 10), sitl.state()
        x, y, _ = sitl.state().believed
        goal = (x - 0.09, y + 0.12)   # 0.15 m: further than a step from any target of the service
        station.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580, goal[0], goal[1], 0,
                                                       0, 0, 0, 0, 0, 0, 0, 0)

        def taken() -> list[dict]:
            return [e for e in _control_events(serve.journal) if e.get("control") == "paused-by-operator"]

        assert wait_until(lambda: taken(), 30), (_guided_target(sitl), goal, pipe_so_far(serve.proc.stderr))
        assert "the service did not send" in taken()[0]["reason"], taken()
        assert wait_until(lambda: not sitl.state().moving and math.dist(sitl.state().believed[:2], goal) < 1e-3,
                          30), sitl.state()
        with sitl._lock:   # the service's link cut: nothing of the rover reaches it on Zenoh
            link = next(t for t in sitl.rover.transports if isinstance(t, ZenohTransport))
            sitl.rover.transports.remove(link)
        try:
            assert wait_until(lambda: _vehicle(session).get("link") == "lost", 30), _vehicle(session)
            reply = query_json(session, MISSION, {"command": "resume", "vehicle": 1})
            assert reply["ok"] and reply["mission"]["paused_by_operator"] == {}, reply
            assert wait_until(lambda: _control_events(serve.journal)[-1].get("link") == "lost", 10), \
                _control_events(serve.journal)[-3:]
            serve.end(signal.SIGKILL)
        finally:
            with sitl._lock:
                sitl.rover.transports.append(link)
        assert _guided_target(sitl) == pytest.approx(goal, abs=1e-6)   # what it holds: the operator's
        legs = sitl.state().legs_completed
        serve.start()

        def driven_on() -> bool:
            target = _guided_target(sitl)
            return target is not None and math.dist(target, goal) > 1e-3 and sitl.state().legs_completed > legs

        assert wait_until(driven_on, 60), (sitl.state(), _guided_target(sitl), _control_events(serve.journal)[-3:],
                                           pipe_so_far(serve.proc.stderr))
        assert sitl.state().mode == GUIDED and sitl.state().armed
        assert len(taken()) == 1, taken()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0 and not query_json(session, HEALTH).get("vehicles_paused_by_operator"):
            time.sleep(0.1)
        health = query_json(session, HEALTH)
        assert health["vehicles_paused_by_operator"] == [], health
