"""The target where it is that the service gives a vehicle before arming it after a hand-back
(service/vehicles.py, the "stay") is journaled as the service's own sent target: a restart
right after it (SIGKILL of ``robustloc serve``, started again on the same SQLite journal)
knows the destination the vehicle then reports as the service's, not an operator's. Over the
real thing: the SITL rover on Zenoh, a ground station (system 255) on the rover's own UDP
link through pymavlink (tests/test_restart_operator_sitl.py's rig)."""

from __future__ import annotations

import math
import signal
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import pipe_so_far, query_json, station_command, wait_until
from robustloc.bridges.autopilot import GUIDED
from test_restart_operator_sitl import MISSION, _control_events, _driven, _rig


@pytest.mark.slow
@pytest.mark.parametrize("armed,meanwhile", [(False, None), (True, None), (True, "fly to here")])
def test_a_restart_right_after_the_target_where_it_is_knows_that_target_as_the_services(tmp_path, armed, meanwhile):
    """The station disarms the rover on its way (its operator's: paused); the resume hands
    it back, and the service sends its target where the rover stopped, then arms it. The
    service is killed at that arm (the rover takes it, or not: ``armed``), before any plan
    after the hand-back, and started again: the rover, in GUIDED, reports the service's
    target where it is; the restored service takes it as its own (no takeover) and drives
    the rover on. With the station's "fly to here" made while the service was down, the
    rover reports that one: the operator's, a takeover, and the service sends nothing over
    it. Before, the restored service knew no target of its own after the hand-back, judged
    no report, and overwrote the operator's destination with its next plan."""
    with _rig(tmp_path, sitl_params=(("WP_SPEED", 0.02),)) as (sitl, station, serve, session):
        _driven(sitl, serve)
        assert wait_until(lambda: sitl.state().moving, 20), sitl.state()
        station_command(station, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)   # the operator's disarm, on its way

        def paused() -> list[dict]:
            return [e for e in _control_events(serve.journal) if e.get("control") == "paused-by-operator"]

        assert wait_until(lambda: paused(), 30), pipe_so_far(serve.proc.stderr)
        assert wait_until(lambda: not sitl.state().moving, 10), sitl.state()
        where = sitl.state().believed[:2]
        killed = threading.Event()
        arm = sitl.rover.arm

        def kill_at_arm(on: bool, *args, **kwargs) -> bool:   # (in the SITL's thread, under its lock)
            if on and not killed.is_set():
                serve.proc.send_signal(signal.SIGKILL)
                serve.proc.wait(timeout=30)
                killed.set()
                if not armed:
                    return False
            return arm(on, *args, **kwargs)

        sitl.rover.arm = kill_at_arm
        reply = query_json(session, MISSION, {"command": "resume", "vehicle": 1})
        assert reply["ok"], reply
        assert wait_until(killed.is_set, 30), pipe_so_far(serve.proc.stderr)
        sitl.rover.arm = arm
        with sitl._lock:
            held = sitl.rover.guided_target
        assert held is not None and math.dist(held, where) < 1e-3, (held, where)   # the stay, taken
        stays = _control_events(serve.journal, "target")
        assert stays and math.dist(stays[-1]["target"], where) < 1e-3, stays   # journaled as the service's
        assert sitl.state().armed == armed and sitl.state().mode == GUIDED
        takeovers, legs = len(paused()), sitl.state().legs_completed
        if meanwhile:   # 0.15 m away: further than a step from any target of the service
            goal = (where[0] - 0.09, where[1] + 0.12)
            station.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580, goal[0], goal[1],
                                                           0, 0, 0, 0, 0, 0, 0, 0, 0)
            assert wait_until(lambda: sitl.rover.guided_target is not None
                              and math.dist(sitl.rover.guided_target, goal) < 1e-3, 10)
        serve.start()
        if not meanwhile:
            assert wait_until(lambda: sitl.state().legs_completed > legs, 60), (sitl.state(), _control_events(
                serve.journal)[-3:], pipe_so_far(serve.proc.stderr))
            assert len(paused()) == takeovers, _control_events(serve.journal)[-3:]
            return
        assert wait_until(lambda: len(paused()) > takeovers, 60), (_control_events(serve.journal)[-3:],
                                                                   pipe_so_far(serve.proc.stderr))
        assert "the service did not send" in paused()[-1]["reason"], paused()[-1]
        t0 = time.monotonic()   # and nothing of the service's replaces the operator's destination
        while time.monotonic() - t0 < 3.0:
            with sitl._lock:
                held = sitl.rover.guided_target
            assert math.dist(held, goal) < 1e-3, (held, goal)
            time.sleep(0.05)
