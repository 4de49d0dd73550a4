"""What a person beside a rover reads from ``robustloc serve``, over the real thing: the
``robustloc sim`` rover (its own process, Zenoh on ``tcp/127.0.0.1``, scouting off, and a UDP
output for MAVProxy), ``robustloc serve`` processes on a SQLite journal, MAVProxy as the ground
station, ``robustloc client`` for the resume.

- A ground station's takeover (MAVProxy's ``mode HOLD`` and "fly to here", a second station's
  HOLD on the vehicle's Zenoh command key) and the hand-back are each one
  line on serve's stderr at the default level, naming the mode and command by name and how to
  hand the vehicle back; a restart on the journal says the vehicle is still its operator's; a
  stalled link's periodic line says the vehicle is lost.
- MAVLink signing that keeps the service and the vehicle apart is named by health and by
  serve's periodic line: the service with another key (the vehicle's frames refused), and the
  service without a key beside a vehicle that signs (heard, every command dropped: health said
  "ok" and the rover never moved). With the vehicle's key none of it is said."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import free_port, query_json, wait_service_reachable, wait_until, zenoh_config
from robustloc.bridges import autopilot, keys
from robustloc.bridges.autopilot import HOLD
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.signing import key_from_passphrase, write_key_file
from test_sim_mavproxy import MAVPROXY, Lines

ROBUSTLOC = [sys.executable, "-m", "robustloc.cli"]
HEALTH = keys.service_queryable("robustloc", "health")
MISSION = keys.service_queryable("robustloc", "mission")
STATE = keys.service_queryable("robustloc", "state")
#: the SITL's home (sim/params.py): MAVProxy's "fly to here" is a point 60 m north-east of it
HOME = (-35.363261, 149.16523)


class Procs:
    """Processes of one test, each ended (SIGTERM, then SIGKILL) at its end."""

    def __init__(self, cwd: Path) -> None:
        self.cwd, self.procs = cwd, []
        self.env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(cwd))

    def start(self, cmd: list[str], **kw) -> subprocess.Popen:
        kw.setdefault("stdout", subprocess.DEVNULL)
        kw.setdefault("stderr", subprocess.DEVNULL)
        p = subprocess.Popen(cmd, cwd=self.cwd, env=self.env, **kw)
        self.procs.append(p)
        return p

    def serve(self, sim_port: int, port: int, *args: str) -> tuple[subprocess.Popen, Lines]:
        p = self.start(ROBUSTLOC + ["serve", "--scenario", "field-100m", "--vehicle", "1", "--max-steps", "2000",
                                    "--zenoh-connect", f"tcp/127.0.0.1:{sim_port}",
                                    "--zenoh-listen", f"tcp/127.0.0.1:{port}", *args],
                       stderr=subprocess.PIPE, text=True)
        return p, Lines(p.stderr)

    @staticmethod
    def end(p: subprocess.Popen) -> None:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.stdin and not p.stdin.closed:
                p.stdin.close()
            self.end(p)


@contextlib.contextmanager
def _procs(tmp_path):
    procs = Procs(tmp_path)
    try:
        yield procs
    finally:
        procs.close()


def _sim(procs: Procs, sim_port: int, *args: str) -> subprocess.Popen:
    return procs.start(ROBUSTLOC + ["sim", "--scenario", "field-100m", "--realtime", "--seed", "3",
                             "--zenoh-listen", f"tcp/127.0.0.1:{sim_port}", *args])


def _health(session) -> dict:
    try:
        return query_json(session, HEALTH)
    except AssertionError:
        return {}


def _vehicle(session) -> dict:
    try:
        return query_json(session, STATE)["vehicles"]["1"]
    except (AssertionError, KeyError):
        return {}


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_a_takeover_and_its_hand_back_are_each_one_line_on_serves_stderr(tmp_path):
    sim_port, port, gcs_port = free_port(), free_port(), free_port("udp")
    with _procs(tmp_path) as procs, zenoh.open(zenoh_config(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        sim = _sim(procs, sim_port, "--udp", f"udpout:127.0.0.1:{gcs_port}")
        gcs = procs.start([sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{gcs_port}",
                           f"--state-basedir={tmp_path}", "--default-modules=mode,arm,cmdlong,misc"],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        out = Lines(gcs.stdout)
        assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])

        def gcs_says(line: str) -> None:
            gcs.stdin.write(line + "\n")
            gcs.stdin.flush()

        serve, err = procs.serve(sim_port, port, "--journal", "field.db")
        wait_service_reachable(s, timeout=60)
        assert wait_until(lambda: query_json(s, MISSION)["mission"]["steps"].get("1", 0) >= 3, 60)

        gcs_says("mode HOLD")
        # last seen in HOLD (4) when its heartbeat came first, in GUIDED when the ack to MAVProxy did
        assert err.wait_for("vehicle 1 paused by its operator (last seen in ", 20), err.lines
        line = next(x for x in err.lines if "paused by its operator" in x)
        assert ("(last seen in HOLD (4), armed): left GUIDED/armed (mode 4, armed True)" in line
                or "system 255 commanded it (MAV_CMD_DO_SET_MODE (176), accepted)" in line), line
        assert "WARNING" in line and "robustloc client mission resume --vehicle 1" in line, line
        # the state query answers from the worker's last snapshot, made after the line is said
        assert wait_until(lambda: _vehicle(s).get("control") == "paused-by-operator", 10), _vehicle(s)

        def hand_back() -> None:
            resume = subprocess.run(ROBUSTLOC + ["client", "--zenoh-connect", f"tcp/127.0.0.1:{port}", "mission",
                                                 "resume", "--vehicle", "1"], capture_output=True, text=True,
                                    timeout=60)
            assert resume.returncode == 0, resume.stderr
            assert err.wait_for("vehicle 1 handed back to the service (resume request for vehicle 1)", 20), err.lines
            assert wait_until(lambda: _vehicle(s).get("link") == "ready", 30), _vehicle(s)

        hand_back()
        # a second ground station joins on the vehicle's Zenoh command key and sets HOLD: the
        # service pauses the vehicle on the command itself or, when the vehicle's answer reaches
        # it first (its COMMAND_ACK to system 255, or its heartbeat in HOLD: the station's frame
        # and the vehicle's answer come to the service on different Zenoh connections, in no
        # set order), on that; one line whichever
        lines = len(err.lines)
        with MavlinkLink(s, 1, side="gcs", source_system=255, source_component=190) as station:
            assert station.wait_for_peer(20)
            station.send(station.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                         M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD, 0, 0, 0, 0, 0))
            # last seen in GUIDED when the command came first (the heartbeat in HOLD not heard yet)
            assert err.wait_for("vehicle 1 paused by its operator (last seen in ", 20), err.lines
            assert wait_until(lambda: _vehicle(s).get("control") == "paused-by-operator", 10), _vehicle(s)
        said = [x for x in err.lines[lines:] if "paused by its operator" in x]
        assert len(said) == 1 and ("system 255 sent it COMMAND_LONG MAV_CMD_DO_SET_MODE (176)" in said[0]
                                   or "system 255 commanded it (MAV_CMD_DO_SET_MODE (176), accepted)" in said[0]
                                   or "left GUIDED/armed (mode 4, armed True)" in said[0]), said
        hand_back()

        # a "fly to here" 60 m away over MAVProxy's own link: acked to MAVProxy alone (Rover answers
        # the asking link), seen by the destination the rover then reports
        gcs_says(f"guided {HOME[0] + 0.0004:.7f} {HOME[1] + 0.0005:.7f} 0")
        assert err.wait_for("it reports a guided target (", 20), err.lines
        assert out.wait_for("Got COMMAND_ACK: DO_REPOSITION: ACCEPTED", 10), out.lines[-10:]
        # one line for each takeover: the heartbeat's "left GUIDED/armed" is said by the first alone
        assert sum("paused by its operator" in x for x in err.lines) == 3, err.lines
        assert not any("vehicle 1 left GUIDED/armed" in x for x in err.lines), err.lines

        procs.end(serve)
        assert serve.returncode == 0
        serve, err = procs.serve(sim_port, port, "--journal", "field.db")
        assert err.wait_for("vehicle 1 is still its operator's (since before the restart: it reports a guided "
                            "target (", 60), err.lines
        wait_service_reachable(s, timeout=60)
        assert _health(s)["vehicles_paused_by_operator"] == [1]
        # heard again (its link no longer waiting), so that a stall of it is a loss
        assert wait_until(lambda: _vehicle(s).get("link") not in (None, "waiting"), 60), _vehicle(s)

        # the rover's link stalls: serve's periodic line says the vehicle is lost, and since when
        sim.send_signal(signal.SIGSTOP)
        try:
            assert err.wait_for("(vehicle 1 lost: its last heartbeat", 60), err.lines
        finally:
            sim.send_signal(signal.SIGCONT)
        line = next(x for x in err.lines if "vehicle 1 lost:" in x)
        assert line.split("waiting for the heartbeat of vehicle 1 on robustloc/1/mavlink/out")[1].startswith(
            " (vehicle 1 lost: its last heartbeat "), line
        assert wait_until(lambda: _vehicle(s).get("link") not in (None, "lost"), 60), _vehicle(s)


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_a_reboot_from_the_station_is_said_once_as_a_reboot_with_what_it_means(tmp_path):
    """MAVProxy's ``reboot`` mid-mission: the rover is silent while it boots, then back in
    MANUAL, disarmed, on a new clock. Serve's stderr says it once, as a reboot that took the
    vehicle out (and, its only vehicle, stopped the mission), and how to drive it again; no
    line before it calls the boot's MANUAL an operator's pause whose resume would be refused.
    Seen in an operator's session (2026-12-18): the SITL came back at once, its boot heartbeat
    read as an operator's, "... until `robustloc client mission resume --vehicle 1`", then the
    resume refused."""
    sim_port, port, gcs_port = free_port(), free_port(), free_port("udp")
    with _procs(tmp_path) as procs, zenoh.open(zenoh_config(connect=(f"tcp/127.0.0.1:{port}",))) as s:
        _sim(procs, sim_port, "--udp", f"udpout:127.0.0.1:{gcs_port}")
        started = time.monotonic()
        gcs = procs.start([sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{gcs_port}",
                           f"--state-basedir={tmp_path}", "--default-modules=mode,arm,cmdlong,misc"],
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        out = Lines(gcs.stdout)
        assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])
        serve, err = procs.serve(sim_port, port, "--journal", "field.db")
        wait_service_reachable(s, timeout=60)
        # up a while (its clock well past the boot's, as in the field): the samples of its new
        # clock stay behind the newest long enough (REBOOT_CONFIRM) to read as the reboot
        assert wait_until(lambda: query_json(s, MISSION)["mission"]["steps"].get("1", 0) >= 3, 60)
        time.sleep(max(0.0, started + 8.0 - time.monotonic()))   # a realtime rover's clock is the wall's
        gcs.stdin.write("reboot\n")
        gcs.stdin.flush()
        assert err.wait_for("vehicle 1 rebooted: ", 30), err.lines
        line = next(x for x in err.lines if "vehicle 1 rebooted: " in x)
        assert "WARNING" in line and "out of the mission (every vehicle rebooted: the mission stopped)" in line, line
        assert "a resume is refused" in line and "new --journal" in line, line
        assert not any("paused by its operator" in x for x in err.lines), err.lines
        assert wait_until(lambda: _health(s).get("vehicles_rebooted") == [1], 10), _health(s)
        health = _health(s)
        assert health["mission"] == "stopped" and health["vehicles_paused_by_operator"] == [], health
        resume = subprocess.run(ROBUSTLOC + ["client", "--zenoh-connect", f"tcp/127.0.0.1:{port}", "mission",
                                             "resume", "--vehicle", "1"], capture_output=True, text=True, timeout=60)
        assert resume.returncode == 1 and "rebooted and is out of the mission" in resume.stderr, resume.stderr


@pytest.mark.slow
def test_signing_that_keeps_the_service_from_the_vehicle_is_named(tmp_path):
    """One signing SITL rover; services with another key, without a key, with its key."""
    for name, phrase in (("rover.key", "field pass"), ("other.key", "not the rover's")):
        write_key_file(str(tmp_path / name), key_from_passphrase(phrase))
    sim_port = free_port()
    with _procs(tmp_path) as procs:
        _sim(procs, sim_port, "--signing-key", "rover.key")

        def run(journal: str, verdict, *args: str) -> tuple[dict, dict, list[str]]:
            """A service's health and vehicle once ``verdict(health, vehicle)`` holds, and its stderr."""
            port = free_port()
            serve, err = procs.serve(sim_port, port, "--journal", journal, *args)
            with zenoh.open(zenoh_config(connect=(f"tcp/127.0.0.1:{port}",))) as s:
                wait_service_reachable(s, timeout=60)
                seen: list[tuple[dict, dict]] = []

                def judged() -> bool:
                    seen.append((_health(s), _vehicle(s)))
                    return verdict(*seen[-1])

                assert wait_until(judged, 60, interval=0.5), (seen[-1:], err.lines)
                health, vehicle = seen[-1]
                if verdict is not ready:   # its periodic line too (every 5 s)
                    assert err.wait_for("sign", 15), err.lines
            procs.end(serve)
            return health, vehicle, err.lines

        def reason(text: str):
            return lambda health, vehicle: any(text in r for r in health.get("reasons", []))

        def ready(health, vehicle):
            return vehicle.get("link") == "ready" and vehicle.get("steps", 0) >= 2

        why = "of its frames refused by MAVLink signing (signed with another key, or replayed): is signing_key " \
              "the vehicle's key?"
        health, vehicle, lines = run("other.db", reason(why), "--signing-key", "other.key")
        assert health["status"] == "degraded" and vehicle["link"] == "waiting", (health, vehicle)
        assert any("waiting for the heartbeat of vehicle 1" in x and why in x for x in lines), lines

        why = "it signs its frames (MAVLink 2 signing), the service has no signing_key and none of its"
        health, vehicle, lines = run("nokey.db", reason(why))
        # heard, its GUIDED and arm dropped: it never moved (health said "ok" here before)
        assert health["status"] == "degraded" and vehicle["link"] != "waiting", (health, vehicle)
        assert vehicle["steps"] == 0 and not vehicle["armed"], vehicle
        assert any(why in x and "WARNING" in x for x in lines), lines

        health, vehicle, lines = run("rover.db", ready, "--signing-key", "rover.key")
        assert not any("sign" in r for r in health["reasons"]), health
        assert not any("sign" in x for x in lines), lines


def test_a_takeover_reason_names_modes_and_commands():
    """The names a person reads in a takeover's line (bridges/autopilot.py), of what pymavlink
    encodes; an unknown mode or command keeps its number."""
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
    hold = mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, HOLD, 0, 0, 0, 0, 0)
    assert autopilot.takeover_by(hold, 1) == "COMMAND_LONG MAV_CMD_DO_SET_MODE (176)"
    assert autopilot.command_name(M.MAV_CMD_DO_REPOSITION) == "MAV_CMD_DO_REPOSITION (192)"
    assert autopilot.command_name(60_000) == "command 60000"
    assert autopilot.mode_name(11) == "RTL (11)" and autopilot.mode_name(12) == "SMART_RTL (12)"
    assert autopilot.mode_name(99) == "mode 99"


def test_a_fleets_signing_vehicle_is_named_beside_one_that_answers(tmp_path):
    """Two real SITL rovers over real Zenoh, a service without a signing_key: vehicle 1 does
    not sign and answers its commands (it becomes ready and moves); vehicle 2 signs, so it
    drops the service's unsigned GUIDED and arm. Vehicle 2's trouble is its own to name:
    vehicle 1's answers are not vehicle 2's."""
    from test_service import Mission
    from robustloc.bridges.signing import SigningConfig, generate_key_file
    from robustloc.service.daemon import Service
    from robustloc.service.watches import SIGNING_UNANSWERED
    from robustloc.sim.sitl import SitlConfig, SitlVehicle

    key = generate_key_file(str(tmp_path / "rover2.key"))
    m = Mission(tmp_path, steps=30, vehicles=(1, 2), command_retry=0.2)
    signed = SitlVehicle(m.sims[1].scenario, SitlConfig(vehicle=2, seed=4, lockstep=True), session=m.pair.b,
                         signing=SigningConfig(key_file=key, timestamp_file=str(tmp_path / "rover2.ts")))
    m.sims[1] = signed
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            two = svc.core.vehicles[2]
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 1, 60), svc.core.state()["vehicles"]
            assert wait_until(lambda: two.configure_commands >= SIGNING_UNANSWERED + 1, 30), two.to_dict(0, None)
            seen = []
            assert wait_until(lambda: seen.append(svc.signing_problems()) or 2 in seen[-1], 15), seen[-1:]
            problems = seen[-1]
            health = svc.health()
        m.stop_sims()
    finally:
        m.close()
    assert 1 not in problems, problems
    assert problems[2].startswith("vehicle 2: it signs its frames (MAVLink 2 signing), the service has no "
                                  "signing_key"), problems
    assert problems[2] in health["reasons"], health


def test_commands_withheld_for_another_service_are_not_left_unanswered(tmp_path):
    """With another service on the prefix the outputs withhold every command (send returns
    False): none went out, so none is the vehicle's to answer and ``commands_unanswered``
    (the signing hint's count) stays 0; once they go out again they count, until an ack."""
    from test_faults_reboot import Rovers

    rig = Rovers(tmp_path, vehicles=(1,), heard=False)
    sent, withholding = rig.out.send, [True]

    def send(vehicle, msg):
        if withholding[0]:
            return False
        sent(vehicle, msg)
        return True

    rig.out.send = send
    try:
        vs = rig.core.vehicles[1]
        for _ in range(8):   # heard, MANUAL and disarmed: the service keeps asking GUIDED and arm
            rig.heartbeat(1, mode=0, armed=False)
            rig.t_ms[1] += 500
            rig.position(1)
            rig.now += 0.5
            rig.core.tick(rig.now)
        assert vs.configure_commands >= 2 and rig.out.sent == []
        assert vs.commands_unanswered == 0
        withholding[0] = False
        for _ in range(4):
            rig.heartbeat(1, mode=0, armed=False)
            rig.now += 0.5
            rig.core.tick(rig.now)
        acked = [m for _v, m in rig.out.sent if m.get_type() == "COMMAND_LONG"]
        assert acked and vs.commands_unanswered == len(acked)
    finally:
        rig.journal.close()
