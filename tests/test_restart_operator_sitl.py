"""The ground station wins across restarts, over the real thing: ``robustloc serve``
processes (killed with SIGKILL or SIGTERM, started again on the same SQLite journal), the
SITL rover over Zenoh on ``tcp/127.0.0.1``, and a ground station (system 255) on the
rover's own UDP link through pymavlink's codec. In process: tests/test_restart_operator.py."""

from __future__ import annotations

import contextlib
import json
import signal
import sqlite3
import subprocess
import sys
import time

import pytest
import zenoh
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import (free_port, journal_event_count, pipe_so_far, query_json, station_command,
                      wait_service_reachable, wait_until, zenoh_config)
from robustloc.bridges import keys
from robustloc.bridges.autopilot import GUIDED, HOLD, MANUAL
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.service.config import SERVICE_SYSTEM_ID, ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.reboots import REBOOT_CONFIRM
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle

PAPER = PRESETS["paper-2016"]
STANDS = 3.0   # s the operator's choice must stand with the restarted service running
MISSION = keys.service_queryable("robustloc", "mission")
HEALTH = keys.service_queryable("robustloc", "health")


def _control_events(journal, kind: str = "control") -> list[dict]:
    """The journal's control events (or those of ``kind``), read-only beside the service writing it."""
    try:
        with sqlite3.connect(f"file:{journal}?mode=ro", uri=True, timeout=1.0) as db:
            rows = db.execute("SELECT payload FROM events WHERE kind=? ORDER BY seq", (kind,)).fetchall()
    except sqlite3.Error:
        return []
    return [json.loads(r[0]) for r in rows]


class Serve:
    """``robustloc serve`` processes on one journal, connected to the test's Zenoh session."""

    def __init__(self, tmp_path, port: int, **service) -> None:
        self.journal = tmp_path / "j.db"
        self.config = tmp_path / "service.toml"
        extra = "".join(f"{k} = {json.dumps(v)}\n" for k, v in service.items())
        self.config.write_text(f'[service]\njournal = "{self.journal}"\nmax_steps = 400\ncandidates = 36\n{extra}'
                               f'[zenoh]\nconnect = ["tcp/127.0.0.1:{port}"]\n')
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "robustloc.cli", "serve", "--config", str(self.config)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def end(self, sig: int) -> None:
        self.proc.send_signal(sig)
        assert self.proc.wait(timeout=30) in (0, -signal.SIGKILL)

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@contextlib.contextmanager
def _rig(tmp_path, sitl_params=(), **service):
    """A SITL rover on the test's session (which listens), a ground station on the rover's own
    UDP link, and :class:`Serve` for the services; yields (sitl, station, serve, session)."""
    port, udp = free_port(), free_port("udp")
    session = zenoh.open(zenoh_config(listen=(f"tcp/127.0.0.1:{port}",)))
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=12, lockstep=False, udp=(f"udpout:127.0.0.1:{udp}",),
                                         params=tuple(sitl_params)), session=session)
    station = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp}", source_system=255, source_component=190)
    serve = Serve(tmp_path, port, **service)
    try:
        with sitl:
            assert station.wait_heartbeat(timeout=10)
            yield sitl, station, serve, session
    finally:
        serve.close()
        station.close()
        session.close()


def _manual_and_disarm(station) -> None:
    """``mode MANUAL``, ``disarm force``, as MAVProxy sends them."""
    station_command(station, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL)
    station_command(station, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)


def _driven(sitl, serve, steps: int = 3) -> None:
    serve.start()
    assert wait_until(lambda: sitl.state().legs_completed >= steps, 60), pipe_so_far(serve.proc.stderr)
    assert sitl.state().mode == GUIDED and sitl.state().armed


def _stands(sitl, mode: int, armed: bool, legs: int) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < STANDS:
        rover = sitl.state()
        assert (rover.mode, rover.armed, rover.legs_completed) == (mode, armed, legs), rover
        time.sleep(0.05)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_mode_and_disarm_made_while_the_service_was_down_stand_after_its_restart(tmp_path, sig):
    with _rig(tmp_path) as (sitl, station, serve, session):
        _driven(sitl, serve)
        serve.end(sig)
        if sig == signal.SIGTERM:   # its on_complete HOLD, journaled as its own
            assert wait_until(lambda: sitl.state().mode == HOLD, 5), sitl.state()
        _manual_and_disarm(station)
        legs = sitl.state().legs_completed
        serve.start()
        assert wait_until(lambda: any(e.get("control") == "paused-by-operator" for e in _control_events(
            serve.journal)), 30), pipe_so_far(serve.proc.stderr)
        _stands(sitl, MANUAL, False, legs)
        wait_service_reachable(session)
        health = query_json(session, HEALTH)
        assert health["vehicles_paused_by_operator"] == [1], health
        why = query_json(session, MISSION, {"command": "status"})["mission"]["paused_by_operator"]["1"]
        assert "(mode 0, armed False)" in why and "while the service was down" in why, why
        # handed back: GUIDED, armed, driven again
        assert query_json(session, MISSION, {"command": "resume", "vehicle": 1})["ok"]
        assert wait_until(lambda: sitl.state().legs_completed >= legs + 2, 60), sitl.state()
        assert sitl.state().mode == GUIDED and sitl.state().armed


@pytest.mark.slow
@pytest.mark.parametrize("auto", [False, True])
def test_the_rovers_own_gcs_failsafe_while_the_service_was_down_follows_auto_resume(tmp_path, auto):
    """The service's heartbeat feeds the rover's GCS failsafe (SYSID_MYGCS = 245): killed, the
    rover holds ("GCS Failsafe"); the restarted service takes it back only with
    ``auto_resume_after_own_failsafe``."""
    params = (("FS_GCS_ENABLE", 1), ("SYSID_MYGCS", SERVICE_SYSTEM_ID), ("FS_TIMEOUT", 1.5))
    with _rig(tmp_path, params, auto_resume_after_own_failsafe=auto) as (sitl, station, serve, session):
        _driven(sitl, serve)
        serve.end(signal.SIGKILL)
        assert wait_until(lambda: sitl.state().mode == HOLD and sitl.state().failsafe, 10), sitl.state()
        legs = sitl.state().legs_completed
        serve.start()
        if auto:
            assert wait_until(lambda: sitl.state().legs_completed >= legs + 2, 60), sitl.state()
            assert sitl.state().mode == GUIDED
            assert not any(e.get("control") == "paused-by-operator" for e in _control_events(serve.journal))
            return
        assert wait_until(lambda: any(e.get("control") == "paused-by-operator" for e in _control_events(
            serve.journal)), 30), pipe_so_far(serve.proc.stderr)
        _stands(sitl, HOLD, True, legs)


@pytest.mark.slow
def test_a_rover_armed_in_manual_before_the_service_starts_is_its_operators(tmp_path):
    with _rig(tmp_path) as (sitl, station, serve, session):
        station_command(station, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)   # "arm throttle", in MANUAL
        assert sitl.state().armed and sitl.state().mode == MANUAL
        serve.start()
        assert wait_until(lambda: any(e.get("control") == "paused-by-operator" for e in _control_events(
            serve.journal)), 30), pipe_so_far(serve.proc.stderr)
        _stands(sitl, MANUAL, True, 0)
        wait_service_reachable(session)
        mission = query_json(session, MISSION, {"command": "status"})["mission"]
        assert mission["paused_by_operator"] == {"1": "armed in mode 0 when first heard: armed by someone else, "
                                                      "not by the service"}, mission
        assert query_json(session, MISSION, {"command": "resume", "vehicle": 1})["ok"]
        assert wait_until(lambda: sitl.state().legs_completed >= 2, 60), sitl.state()


@pytest.mark.slow
def test_a_rover_rebooted_mid_mission_stays_out_after_the_service_restarts(tmp_path, zenoh_pair):
    """MAVProxy's ``reboot`` (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) while the service runs, then
    the service stopped and started again on the same journal once the rover's new clock has
    passed the old one: still rebooted, no command, no new pose."""
    config = ServiceConfig(vehicles=(1,), max_steps=400, candidates=36, journal=str(tmp_path / "j.db"))
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=4, lockstep=False), session=zenoh_pair.b)
    station = MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=190)
    try:
        with sitl:
            with Service(config, session=zenoh_pair.a) as svc:
                assert wait_until(lambda: svc.core.vehicles[1].steps >= 2, 30)
                old = sitl.rover.time_ms
                station.send(station.mav.command_long_encode(1, 1, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0,
                                                             1, 0, 0, 0, 0, 0, 0))
                assert wait_until(lambda: svc.core.vehicles[1].link == "rebooted", REBOOT_CONFIRM + 10)
            odometry = journal_event_count(config.journal, "odometry")
            assert wait_until(lambda: sitl.rover.reboots == 1 and sitl.rover.time_ms > old + 1000, 60)
            with Service(config, session=zenoh_pair.a) as svc:
                health = keys.service_queryable("robustloc", "health")
                assert wait_until(lambda: query_json(zenoh_pair.b, health)["vehicles_rebooted"] == [1], 10)
                reply = query_json(zenoh_pair.b, health)
                assert reply["status"] == "degraded" and "vehicle 1: rebooted, out of the mission" in reply["reasons"]
                for command in ({"command": "start"}, {"command": "resume"}, {"command": "resume", "vehicle": 1}):
                    answer = query_json(zenoh_pair.b, keys.service_queryable("robustloc", "mission"), command)
                    assert answer["ok"] is False and "rebooted" in answer["error"], answer
                t0 = time.monotonic()
                while time.monotonic() - t0 < STANDS:   # heartbeats and telemetry keep coming: nothing sent
                    rover = sitl.state()
                    assert not rover.armed and rover.mode != GUIDED, rover
                    time.sleep(0.05)
                assert svc.core.counters["mavlink.HEARTBEAT"] >= 2
                assert svc.core.counters["command.set_mode"] == svc.core.counters["command.arm"] == 0
            assert journal_event_count(config.journal, "odometry") == odometry
    finally:
        station.close()


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_fly_to_here_made_while_the_service_was_down_stands_after_its_restart(tmp_path, sig):
    """The station's "fly to here" (SET_POSITION_TARGET_LOCAL_NED on its own link) while the
    service is down: after a SIGKILL the rover is still GUIDED (the restarted service waits
    for the destination it reports before sending a target), after a SIGTERM the station
    first puts it back in GUIDED from the service's HOLD. Either way it is its operator's and
    its destination stands."""
    with _rig(tmp_path) as (sitl, station, serve, session):
        _driven(sitl, serve)
        serve.end(sig)
        if sig == signal.SIGTERM:
            assert wait_until(lambda: sitl.state().mode == HOLD, 5), sitl.state()
            station_command(station, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        x, y, _ = sitl.state().believed
        goal = (x - 3.0, y + 4.0)
        station.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 3580, goal[0], goal[1], 0,
                                                       0, 0, 0, 0, 0, 0, 0, 0)

        def goal_set() -> bool:
            with sitl._lock:
                g = sitl.rover.guided_target
            return g is not None and abs(g[0] - goal[0]) < 1e-3 and abs(g[1] - goal[1]) < 1e-3

        assert wait_until(goal_set, 10), "the rover did not take the station's target"
        serve.start()
        assert wait_until(lambda: any(e.get("control") == "paused-by-operator" for e in _control_events(
            serve.journal)), 30), pipe_so_far(serve.proc.stderr)
        t0 = time.monotonic()
        while time.monotonic() - t0 < STANDS:   # the operator's destination stands
            assert goal_set() and sitl.state().mode == GUIDED, sitl.state()
            time.sleep(0.05)
        health = query_json(session, HEALTH)
        assert health["vehicles_paused_by_operator"] == [1], health
