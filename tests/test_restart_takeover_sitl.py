"""A restart while an operator has the rover, over the real thing: ``robustloc serve``
(killed with SIGKILL and started again on the same SQLite journal, or left running), the
SITL rover over Zenoh on ``tcp/127.0.0.1``, a ground station (system 255) on the rover's
own UDP link through pymavlink's codec. The rover arrives at the service's target; the
step's bearing is held back (the goniometer's reading kept by the test, as a sensor's cache
holds it); the station's ``mode MANUAL`` takes the rover; the bearing is delivered late,
after the restart. Restarted or not, it completes the step, the rover stays the operator's,
and the resume drives it on. In process: tests/test_restart_takeover.py."""

from __future__ import annotations

import json
import signal
import sqlite3
import threading
import time

import pytest
import zenoh
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import free_port, pipe_so_far, query_json, station_command, wait_service_reachable, wait_until, \
    zenoh_config
from robustloc.bridges import keys
from robustloc.bridges.autopilot import GUIDED, MANUAL
from robustloc.sim.sitl import SitlConfig, SitlVehicle
from test_restart_operator_sitl import PAPER, STANDS, Serve

STATE = keys.service_queryable("robustloc", "state")
MISSION = keys.service_queryable("robustloc", "mission")
HEALTH = keys.service_queryable("robustloc", "health")


def _events(journal, kind: str) -> list[dict]:
    """The journal's events of ``kind``, read-only beside the service writing it."""
    try:
        with sqlite3.connect(f"file:{journal}?mode=ro", uri=True, timeout=1.0) as db:
            rows = db.execute("SELECT payload FROM events WHERE kind=? ORDER BY seq", (kind,)).fetchall()
    except sqlite3.Error:
        return []
    return [json.loads(r[0]) for r in rows]


def _takeover(journal) -> dict | None:
    return next((p for p in reversed(_events(journal, "control")) if p.get("control") == "paused-by-operator"), None)


def _vehicle(session) -> dict:
    return query_json(session, STATE)["vehicles"]["1"]


@pytest.mark.slow
@pytest.mark.parametrize("restart", [False, True])
def test_the_steps_bearing_delivered_after_a_restart_during_a_takeover_completes_the_step_as_live(tmp_path, restart):
    port, udp = free_port(), free_port("udp")
    session = zenoh.open(zenoh_config(listen=(f"tcp/127.0.0.1:{port}",)))
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=12, lockstep=False, goniometer=False,
                                         udp=(f"udpout:127.0.0.1:{udp}",)), session=session)
    bearings = session.declare_publisher(keys.bearing("robustloc", 1))
    holding, held = threading.Event(), []

    def sensor(reading) -> None:   # the goniometer, through the test: held back once asked
        if holding.is_set():
            held.append(reading)
        else:
            bearings.put(reading.to_message().to_bytes())

    sitl.add_bearing_sink(sensor)
    station = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp}", source_system=255, source_component=190)
    serve = Serve(tmp_path, port, bearing_timeout=60.0)   # the step waits for its bearing, however late
    try:
        with sitl:
            assert station.wait_heartbeat(timeout=10)
            serve.start()
            assert wait_until(lambda: sitl.state().legs_completed >= 3, 60), pipe_so_far(serve.proc.stderr)
            wait_service_reachable(session)
            holding.set()
            assert wait_until(lambda: held, 30), sitl.state()   # the next arrival's bearing, kept
            assert wait_until(lambda: _vehicle(session)["phase"] == "awaiting-bearing", 10), _vehicle(session)
            steps, legs = _vehicle(session)["steps"], sitl.state().legs_completed
            station_command(station, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL)
            assert wait_until(lambda: _takeover(serve.journal), 10), pipe_so_far(serve.proc.stderr)
            fact = _takeover(serve.journal)
            assert fact["since"] >= fact["arrived"] and fact["samples"], fact
            step_bearing = min((r for r in held if r.time >= fact["arrived"] - 1e-6), key=lambda r: r.time)
            assert step_bearing.time <= fact["since"]   # taken before the operator took the rover
            wait_until(lambda: query_json(session, MISSION, {"command": "status"})["mission"]["paused_by_operator"],
                       10)
            why = query_json(session, MISSION, {"command": "status"})["mission"]["paused_by_operator"]
            assert why == {"1": fact["reason"]}, why
            if restart:
                serve.end(signal.SIGKILL)
                serve.start()
                wait_service_reachable(session)
                assert wait_until(lambda: query_json(session, STATE)["vehicles"]["1"]["mode"] == MANUAL, 30)
            shown = _vehicle(session)
            assert (shown["control"], shown["control_reason"], shown["phase"], shown["steps"]) == \
                ("paused-by-operator", fact["reason"], "awaiting-bearing", steps), shown
            bearings_before = len(_events(serve.journal, "bearing"))
            bearings.put(step_bearing.to_message().to_bytes())   # delivered late
            assert wait_until(lambda: len(_events(serve.journal, "bearing")) > bearings_before, 20), \
                pipe_so_far(serve.proc.stderr)
            last = _events(serve.journal, "bearing")[-1]
            assert (last["time"], last["completes_step"]) == (pytest.approx(step_bearing.time), True), last
            assert "placement" not in last, last   # placed where the rover was, at its own sigma
            assert wait_until(lambda: _vehicle(session)["steps"] == steps + 1, 10), _vehicle(session)
            assert _vehicle(session)["phase"] == "idle"
            health = query_json(session, HEALTH)
            assert health["vehicles_paused_by_operator"] == [1], health
            t0 = time.monotonic()
            while time.monotonic() - t0 < STANDS:   # the operator's MANUAL stands: nothing sent to it
                rover = sitl.state()
                assert (rover.mode, rover.legs_completed) == (MANUAL, legs), rover
                time.sleep(0.05)
            holding.clear()
            assert query_json(session, MISSION, {"command": "resume", "vehicle": 1})["ok"]
            assert wait_until(lambda: sitl.state().legs_completed >= legs + 2, 60), sitl.state()
            assert sitl.state().mode == GUIDED and _vehicle(session)["control"] == "service"
    finally:
        serve.close()
        bearings.undeclare()
        station.close()
        session.close()
