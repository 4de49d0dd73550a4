"""A ground station's flight plan on the SITL rover: the MAVLink mission protocol as ArduPilot
answers it (sim/mission.py), and AUTO flying it.

- Through real MAVProxy with the service behind it (the rover's one UDP link is MAVProxy's
  master, MAVProxy forwards everything to the service's bridge, as ``sim_vehicle.py --out``
  does: the service hears the rover's answers to MAVProxy): ``wp load`` of a small file
  completes (MISSION_ACK accepted) and is no takeover; ``wp list`` reads the plan back;
  ``mode AUTO`` is the operator's, the service yields at once and sends nothing while the
  rover flies the plan to its end. ``wp clear`` (its ack follows no request, as a guided
  waypoint's) is no takeover either; a ``guided`` is, by its forwarded ack, with the
  destination reports off. Beside the service, on a link of its own, MAVProxy's upload is
  answered on its link only: the service hears none of it.
- In process, each message packed and parsed by pymavlink's codec: requests re-sent, an
  item out of sequence, another station's upload refused, a stalled upload cancelled,
  a download (MISSION_REQUEST too), a clear, AUTO refused without a plan; AUTO runs or
  skips the items that are not waypoints as Rover's does."""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import free_port, open_zenoh_pair, wait_until
from robustloc.bridges import keys
from robustloc.bridges.router import UdpRouter
from robustloc.bridges.zenoh_session import declare_bearing_publisher
from robustloc.service.config import ServiceConfig
from robustloc.sim.ardupilot import AUTO, GUIDED, HOLD
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim import mission as mission_module
from robustloc.sim.protocol import Rover
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle
from robustloc.sim.telemetry import DEFAULT_ORIGIN, latlon, north_east
from test_operator import MAVPROXY, _beside_mavproxy, _close, _commands, _say
from test_sim_mavproxy import Lines

PAPER = PRESETS["paper-2016"]
#: waypoints (m, LOCAL_NED) of the operator's plan, near the paper-2016 mission
WAYPOINTS = ((0.6, 0.4), (0.9, -0.3))


def _plan_file(path, origin=DEFAULT_ORIGIN) -> list[tuple[float, float]]:
    """A QGC WPL 110 file as MAVProxy's ``wp save`` writes it: home, then WAYPOINTS; their (lat, lon)."""
    points = [latlon(np.array(p), origin) for p in WAYPOINTS]
    lines = ["QGC WPL 110", f"0\t1\t0\t16\t0\t0\t0\t0\t{origin[0]:.7f}\t{origin[1]:.7f}\t{origin[2]:.2f}\t1"]
    lines += [f"{i}\t0\t3\t16\t0\t0\t0\t0\t{lat:.7f}\t{lon:.7f}\t0.00\t1" for i, (lat, lon) in enumerate(points, 1)]
    path.write_text("\n".join(lines) + "\n")
    return points


@contextlib.contextmanager
def _behind_mavproxy(tmp_path, seed: int, modules: str = "mode,arm,cmdlong,misc,wp", **config):
    """The rover's one UDP link is MAVProxy's master; MAVProxy's ``--out`` goes to a
    UdpRouter (vehicle side, Zenoh session b), the service is on session a; the goniometer's
    bearings go on Zenoh directly (a sensor link of its own). Yields (service, rover, MAVProxy,
    its output lines) with the rover and the service running."""
    rover_port, out_port = free_port("udp"), free_port("udp")
    pair = open_zenoh_pair()
    cfg = ServiceConfig(**{"vehicles": (1,), "max_steps": 400, "candidates": 72, "journal": str(tmp_path / "j.db"),
                           **config})
    sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=seed, lockstep=False, udp=(f"udpout:127.0.0.1:{rover_port}",)))
    bearings = declare_bearing_publisher(pair.b, keys.bearing("robustloc", 1))
    sitl.rover.bearing_sinks.append(lambda r: bearings.put(r.to_message().to_bytes()))
    bridge = UdpRouter(pair.b, 1, f"udpin:127.0.0.1:{out_port}", endpoint_role="vehicle")
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(tmp_path))
    proc = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{rover_port}", f"--out=udpout:127.0.0.1:{out_port}",
         f"--state-basedir={tmp_path}", f"--default-modules={modules}"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path)
    out = Lines(proc.stdout)
    try:
        with bridge, Service(cfg, session=pair.a) as svc, sitl:
            yield svc, sitl, proc, out
    finally:
        bearings.undeclare()
        _close(proc, pair)


def _load_beside_the_mission(svc: Service, proc, out, plan):
    """Once MAVProxy sees the rover and the service has made two steps, ``wp load plan``
    until its MISSION_ACK; returns the vehicle's state in the service."""
    vs = svc.core.vehicles[1]
    assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])
    assert wait_until(lambda: vs.steps >= 2, 30), "the mission did not start"
    _say(proc, f"wp load {plan}")
    assert out.wait_for("Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 20), "\n".join(out.lines[-20:])
    return vs


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_mavproxy_uploads_a_plan_lists_it_and_its_auto_takes_the_rover_from_the_service(tmp_path):
    plan = tmp_path / "plan.txt"
    points = _plan_file(plan)
    with _behind_mavproxy(tmp_path, seed=11) as (svc, sitl, proc, out):
        vs = _load_beside_the_mission(svc, proc, out, plan)
        assert any("Loaded 3 waypoint" in line for line in out.lines), "\n".join(out.lines[-20:])
        assert sitl.rover.mission.present() and len(sitl.rover.mission.items) == 3
        # the upload changes nothing the rover does: no takeover, the mission goes on
        steps = vs.steps
        assert wait_until(lambda: vs.steps >= steps + 2, 30), (vs.control, vs.control_reason)
        assert vs.control == "service" and svc.core.counters["mavlink.mission_ack_for_other"] >= 1
        _say(proc, "wp list")
        assert out.wait_for("Saved 3 waypoints", 20), "\n".join(out.lines[-20:])
        listed = [line.split() for line in out.lines if line.startswith("16 3 ")]
        assert len(listed) == 2, out.lines[-20:]
        for row, (lat, lon) in zip(listed, points):
            assert float(row[2]) == pytest.approx(lat, abs=1.5e-7) and float(row[3]) == pytest.approx(lon, abs=1.5e-7)
        # AUTO: the operator's; the service yields at once and sends nothing while the plan is flown
        _say(proc, "mode AUTO")
        assert wait_until(lambda: vs.control == "paused-by-operator", 10), "\n".join(out.lines[-20:])
        sent, steps, since = _commands(svc), vs.steps, vs.operator_since
        assert sitl.state().mode == AUTO and sitl.state().armed

        def at_the_end() -> bool:
            rover = sitl.state()
            return not rover.moving and math.dist(rover.believed[:2], WAYPOINTS[-1]) < 0.05
        assert wait_until(at_the_end, 60), (sitl.state(), out.lines[-10:])
        assert out.wait_for("Mission Complete", 10), "\n".join(out.lines[-20:])
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:   # it stays there, in AUTO, the service silent
            assert sitl.state().mode == AUTO and not sitl.state().moving
            time.sleep(0.05)
        # what the rover flew in AUTO is no step: the one step that may still be completed
        # is the service's own, by its arrival bearing taken before the takeover (in flight
        # or staged when AUTO was seen; the journal's bearings below)
        assert _commands(svc) == sent and vs.steps - steps in (0, 1) and vs.control == "paused-by-operator", \
            (vs.steps, steps)
    with Journal(svc.config.journal) as j:
        bearings = [e.payload for e in j.events(("bearing",))]
    assert bearings and not any(b["completes_step"] for b in bearings if b["time"] > since + 1e-6), \
        [(b["time"], b["completes_step"]) for b in bearings[-6:]]


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_mavproxys_wp_clear_beside_a_guided_mission_is_no_takeover(tmp_path):
    """``wp clear`` (MISSION_CLEAR_ALL) while the service drives the rover in GUIDED: the
    rover's accepted MISSION_ACK follows no MISSION_REQUEST, as a guided waypoint's does, but
    the rover goes on to the service's target (its reported destination says so): the plan
    is the operator's to change, the vehicle stays the service's."""
    plan = tmp_path / "plan.txt"
    _plan_file(plan)
    with _behind_mavproxy(tmp_path, seed=12) as (svc, sitl, proc, out):
        vs = _load_beside_the_mission(svc, proc, out, plan)
        assert wait_until(lambda: sitl.rover.mission.present(), 10)
        # the clear is told from a guided waypoint by the rover's reported destination: first
        # the service has heard one (on a loaded machine none may have come yet after two steps)
        assert wait_until(lambda: vs.reports.last is not None and svc.core.clock() - vs.reports.last < 1.0, 20)
        acks = svc.core.counters["mavlink.mission_ack_for_other"]
        _say(proc, "wp clear")
        assert wait_until(lambda: not sitl.rover.mission.items, 10), "\n".join(out.lines[-20:])
        assert wait_until(lambda: svc.core.counters["mavlink.mission_ack_for_other"] > acks, 10)
        steps = vs.steps
        assert wait_until(lambda: vs.steps >= steps + 2, 30), (vs.control, vs.control_reason)
        assert vs.control == "service", vs.control_reason
        assert svc.core.counters["vehicle.paused_by_operator"] == 0
        assert svc.core.counters["vehicle.mission_ack_unexplained"] >= 1
        assert svc.core.counters["vehicle.mission_ack_no_waypoint"] >= 1
        assert sitl.state().mode == GUIDED and sitl.state().armed


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_mavproxys_guided_behind_it_pauses_the_rover_by_its_ack_with_reports_off(tmp_path):
    """``guided LAT LON ALT`` from MAVProxy with the service behind it and ``target_reports =
    false``: MAVProxy sends it as MAV_CMD_DO_REPOSITION (or, to an autopilot without it, a
    MISSION_ITEM_INT with current = 2); the rover's accepted ack to MAVProxy, forwarded, is
    the one sign, and pauses the vehicle."""
    with _behind_mavproxy(tmp_path, seed=13, target_reports=False) as (svc, sitl, proc, out):
        vs = svc.core.vehicles[1]
        assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])
        assert wait_until(lambda: vs.steps >= 2, 30), "the mission did not start"
        # a refused command of MAVProxy's, its ack forwarded: its own business, no refusal of the service's
        c, refused = svc.core.counters, svc.core.counters["rejected.mavlink"]
        _say(proc, "long DO_SET_MODE 1 9999")
        assert wait_until(lambda: c["mavlink.ack_for_other"] >= 1, 10), "\n".join(out.lines[-10:])
        assert c["rejected.mavlink"] == refused and vs.control == "service", vs.control_reason
        here = sitl.state().believed
        lat, lon = latlon(np.array([here[0] + 0.5, here[1]]), sitl.rover.origin)
        deadline = time.monotonic() + 15
        while vs.control != "paused-by-operator" and time.monotonic() < deadline:
            _say(proc, f"guided {lat:.7f} {lon:.7f} 0")
            wait_until(lambda: vs.control == "paused-by-operator", 1.5)
        why = vs.control_reason
        assert vs.control == "paused-by-operator" and why.startswith("system 255 ") and "accepted" in why, why
        assert c["mavlink.ack_for_other"] + c["mavlink.mission_ack_for_other"] >= 1


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_mavproxys_upload_on_a_link_of_its_own_is_answered_there_only(tmp_path):
    """MAVProxy on the rover's UDP link, the service on its Zenoh link (a radio of its own):
    the upload completes at MAVProxy, and the service hears none of its requests or acks,
    as Rover answers the mission protocol on the asking link only (MissionItemProtocol.cpp)."""
    pair, config, sitl, proc, out = _beside_mavproxy(tmp_path, seed=11, modules="mode,arm,cmdlong,misc,wp")
    plan = tmp_path / "plan.txt"
    _plan_file(plan)
    try:
        with Service(config, session=pair.a) as svc, sitl:
            vs = _load_beside_the_mission(svc, proc, out, plan)
            assert sitl.rover.mission.present() and len(sitl.rover.mission.items) == 3
            c = svc.core.counters
            assert c["mavlink.MISSION_REQUEST_INT"] == 0 and c["mavlink.MISSION_ACK"] == 0, dict(c)
            assert vs.control == "service", vs.control_reason
        sitl.stop()
    finally:
        _close(proc, pair)


# ------------------------------------------------------------------ in process, through the codec

class _Wire:
    """A transport that packs each message with pymavlink's codec and parses it back."""

    def __init__(self) -> None:
        self.sent: list = []
        self._mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self._parser = M.MAVLink(None)

    def send(self, msg) -> None:
        self.sent.append(self._parser.decode(bytearray(msg.pack(self._mav))))

    def of(self, kind: str) -> list:
        return [m for m in self.sent if m.get_type() == kind]


def _station(system: int = 255):
    return M.MAVLink(None, srcSystem=system, srcComponent=190)


def _give(rover: Rover, gcs, msg, wall: float) -> None:
    rover.handle(gcs.decode(bytearray(msg.pack(gcs))), wall)


def _item(gcs, seq: int, lat: float, lon: float, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
    return gcs.mission_item_int_encode(1, 1, seq, frame, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                       round(lat * 1e7), round(lon * 1e7), 0.0, M.MAV_MISSION_TYPE_MISSION)


def test_the_mission_protocol_as_ardupilot_answers_it():
    rover, wire = Rover(PAPER, seed=1), _Wire()
    rover.transports.append(wire)
    rover.start(0.0)
    gcs, other = _station(), _station(254)
    points = [latlon(np.array(p), rover.origin) for p in ((0.0, 0.0), *WAYPOINTS)]
    assert not rover.set_mode(AUTO)                                  # no plan yet
    _give(rover, gcs, gcs.mission_count_encode(1, 1, 3, M.MAV_MISSION_TYPE_MISSION), 1.0)
    assert [r.seq for r in wire.of("MISSION_REQUEST_INT")] == [0]
    assert wire.of("MISSION_REQUEST_INT")[-1].target_system == 255
    rover.service(1.5)
    assert len(wire.of("MISSION_REQUEST_INT")) == 1
    rover.service(2.1)                                               # no item for more than 1 s: asked again
    assert [r.seq for r in wire.of("MISSION_REQUEST_INT")] == [0, 0]
    _give(rover, other, other.mission_count_encode(1, 1, 2, M.MAV_MISSION_TYPE_MISSION), 2.2)
    assert wire.of("MISSION_ACK")[-1].type == M.MAV_MISSION_DENIED and wire.of("MISSION_ACK")[-1].target_system == 254
    _give(rover, gcs, _item(gcs, 1, *points[1]), 2.3)                # out of sequence: refused, the upload goes on
    assert wire.of("MISSION_ACK")[-1].type == M.MAV_MISSION_INVALID_SEQUENCE
    for seq, p in enumerate(points):
        _give(rover, gcs, _item(gcs, seq, *p), 2.4 + seq * 0.1)
    assert [r.seq for r in wire.of("MISSION_REQUEST_INT")] == [0, 0, 1, 2]
    ack = wire.of("MISSION_ACK")[-1]
    assert (ack.type, ack.target_system, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, 255, M.MAV_MISSION_TYPE_MISSION)
    assert rover.mission.present() and rover.mission.upload is None
    rover.service(20.0)                                              # done: nothing re-sent or cancelled
    assert len(wire.of("MISSION_REQUEST_INT")) == 4 and wire.of("MISSION_ACK")[-1] is ack

    # download: the count, each item; item 0 is home; MISSION_REQUEST answered in degrees
    _give(rover, gcs, gcs.mission_request_list_encode(1, 1, M.MAV_MISSION_TYPE_MISSION), 21.0)
    assert wire.of("MISSION_COUNT")[-1].count == 3
    for seq in range(3):
        _give(rover, gcs, gcs.mission_request_int_encode(1, 1, seq, M.MAV_MISSION_TYPE_MISSION), 21.1)
    got = wire.of("MISSION_ITEM_INT")[-3:]
    assert [g.seq for g in got] == [0, 1, 2]
    assert (got[2].x, got[2].y) == (round(points[2][0] * 1e7), round(points[2][1] * 1e7))
    home = latlon(rover.home, rover.origin)
    assert (got[0].x, got[0].y) == (round(home[0] * 1e7), round(home[1] * 1e7))
    _give(rover, gcs, gcs.mission_request_encode(1, 1, 1, M.MAV_MISSION_TYPE_MISSION), 21.2)
    assert wire.of("MISSION_ITEM")[-1].x == pytest.approx(points[1][0], abs=4e-6)   # float32 degrees: ~4e-6 apart
    _give(rover, gcs, gcs.mission_request_int_encode(1, 1, 3, M.MAV_MISSION_TYPE_MISSION), 21.3)
    assert wire.of("MISSION_ACK")[-1].type == M.MAV_MISSION_INVALID_SEQUENCE
    _give(rover, gcs, gcs.mission_request_list_encode(1, 1, M.MAV_MISSION_TYPE_FENCE), 21.4)
    assert wire.of("MISSION_ACK")[-1].type == M.MAV_MISSION_UNSUPPORTED

    # a stalled upload is cancelled; the plan before it stands
    _give(rover, gcs, gcs.mission_count_encode(1, 1, 5, M.MAV_MISSION_TYPE_MISSION), 30.0)
    rover.service(30.0 + mission_module.UPLOAD_TIMEOUT + 0.1)
    assert wire.of("MISSION_ACK")[-1].type == M.MAV_MISSION_OPERATION_CANCELLED
    assert rover.mission.upload is None and len(rover.mission.items) == 3

    # AUTO flies it: armed, to each waypoint, MISSION_ITEM_REACHED for each
    assert rover.set_mode(AUTO) and rover.arm(True)
    assert rover.busy and wire.of("MISSION_CURRENT")[-1].seq == 1
    for _ in range(100_000):   # 1000 s of driving at most; each arrival starts the next leg
        if not rover.busy:
            break
        rover.advance(10_000, 40.0)
    assert [r.seq for r in wire.of("MISSION_ITEM_REACHED")] == [1, 2]
    assert rover.belief == pytest.approx(np.array(WAYPOINTS[-1]), abs=0.012)   # to the degE7 (1.1 cm)
    texts = [bytes(t.text, "latin-1") if isinstance(t.text, str) else t.text for t in wire.of("STATUSTEXT")]
    assert any(b"Mission Complete" in t for t in texts)

    # flown to its end: AUTO again (after a HOLD) flies it again from its first item
    assert rover.set_mode(HOLD) and rover.set_mode(AUTO)
    assert rover.busy and wire.of("MISSION_CURRENT")[-1].seq == 1

    _give(rover, gcs, gcs.mission_clear_all_encode(1, 1, M.MAV_MISSION_TYPE_MISSION), 50.0)
    assert wire.of("MISSION_ACK")[-1].type == M.MAV_MISSION_ACCEPTED and not rover.mission.present()


def test_auto_runs_or_skips_the_other_items_as_rovers_auto_does():
    """A plan with more than waypoints (Rover/mode_auto.cpp): DO_CHANGE_SPEED sets the
    speed of the legs after it, a command Rover's AUTO does not know (NAV_TAKEOFF) is passed
    over with "Skipping invalid cmd #22", one the SITL does not simulate (NAV_LOITER_TIME)
    with a STATUSTEXT saying so, a frame with no position is passed over, and
    NAV_RETURN_TO_LAUNCH drives home; MISSION_CURRENT and MISSION_ITEM_REACHED name only the
    items driven to."""
    rover, wire = Rover(PAPER, seed=1), _Wire()
    rover.transports.append(wire)
    rover.start(0.0)
    gcs = _station()
    wp = latlon(np.array(WAYPOINTS[0]), rover.origin)

    def item(seq, command, params=(0, 0, 0, 0), at=(0.0, 0.0), frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
        return gcs.mission_item_int_encode(1, 1, seq, frame, command, 0, 1, *params, round(at[0] * 1e7),
                                           round(at[1] * 1e7), 0.0, M.MAV_MISSION_TYPE_MISSION)

    plan = [item(0, M.MAV_CMD_NAV_WAYPOINT, at=wp),
            item(1, M.MAV_CMD_DO_CHANGE_SPEED, (1, 0.3, -1, 0)),
            item(2, M.MAV_CMD_NAV_TAKEOFF, at=wp),
            item(3, M.MAV_CMD_NAV_LOITER_TIME, (5, 0, 0, 0), at=wp),
            item(4, M.MAV_CMD_NAV_WAYPOINT, at=(0, 0), frame=M.MAV_FRAME_LOCAL_NED),
            item(5, M.MAV_CMD_NAV_WAYPOINT, at=wp),
            item(6, M.MAV_CMD_NAV_RETURN_TO_LAUNCH)]
    _give(rover, gcs, gcs.mission_count_encode(1, 1, len(plan), M.MAV_MISSION_TYPE_MISSION), 1.0)
    for k, msg in enumerate(plan):
        _give(rover, gcs, msg, 1.1 + 0.01 * k)
    assert wire.of("MISSION_ACK")[-1].type == M.MAV_MISSION_ACCEPTED and len(rover.mission.items) == 7
    assert rover.speed_override is None
    assert rover.set_mode(AUTO) and rover.arm(True)
    assert rover.busy and rover.speed_override == pytest.approx(0.3)
    assert rover.leg.duration_us == pytest.approx(1e6 * math.dist(rover.home, WAYPOINTS[0]) / 0.3, rel=0.05)
    for _ in range(100_000):
        if not rover.busy:
            break
        rover.advance(10_000, 40.0)
    assert [r.seq for r in wire.of("MISSION_CURRENT")] == [5, 6]
    assert [r.seq for r in wire.of("MISSION_ITEM_REACHED")] == [5, 6]
    assert rover.belief == pytest.approx(rover.home, abs=0.012)   # home again, where it started
    texts = [t.text if isinstance(t.text, str) else t.text.decode("latin-1") for t in wire.of("STATUSTEXT")]
    assert "Skipping invalid cmd #22" in texts and "SITL: cmd #19 not simulated, skipped" in texts, texts
    assert texts[-1] == "Mission Complete", texts



def test_a_plans_speed_is_its_own_rtl_drives_at_rtl_speed_and_a_mode_change_resets_it():
    """As Rover does: DO_CHANGE_SPEED sets the speed of the mode it runs in; its
    NAV_RETURN_TO_LAUNCH enters RTL (ModeAuto::start_RTL), which drives at RTL_SPEED (0:
    WP_SPEED, 0: CRUISE_SPEED), not at the plan's speed; and every mode's entry starts from
    the parameters' speed again (AR_WPNav::init), so a plan's speed does not follow the rover
    into the GUIDED the service drives it in next."""
    gcs = _station()

    def flying() -> Rover:   # AUTO on a plan: home, the plan's speed, a waypoint, home again
        rover = Rover(PAPER, seed=1)
        rover.transports.append(_Wire())
        rover.start(0.0)
        wp = latlon(np.array(WAYPOINTS[0]), rover.origin)

        def item(seq, command, params=(0, 0, 0, 0), at=(0.0, 0.0)):
            return gcs.mission_item_int_encode(1, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 1, *params,
                                               round(at[0] * 1e7), round(at[1] * 1e7), 0.0, M.MAV_MISSION_TYPE_MISSION)

        plan = [item(0, M.MAV_CMD_NAV_WAYPOINT, at=wp), item(1, M.MAV_CMD_DO_CHANGE_SPEED, (1, 0.6 * cruise, -1, 0)),
                item(2, M.MAV_CMD_NAV_WAYPOINT, at=wp), item(3, M.MAV_CMD_NAV_RETURN_TO_LAUNCH)]
        _give(rover, gcs, gcs.mission_count_encode(1, 1, len(plan), M.MAV_MISSION_TYPE_MISSION), 1.0)
        for k, msg in enumerate(plan):
            _give(rover, gcs, msg, 1.1 + 0.01 * k)
        assert len(rover.mission.items) == 4
        assert rover.set_mode(AUTO) and rover.arm(True)
        assert rover.leg.duration_us == pytest.approx(1e6 * out / (0.6 * cruise), rel=0.05)   # the plan's speed
        return rover

    cruise = Rover(PAPER, seed=1).params["CRUISE_SPEED"]   # 0.1 m/s: 0.6 of it is above Rover's least, 0.05
    out = math.dist(PAPER.start, WAYPOINTS[0])
    rover = flying()
    for _ in range(100_000):
        if rover.mission_seq == 3:
            break
        rover.advance(10_000, 40.0)
    assert rover.busy, "the RTL item is driven"
    home = math.dist(rover.leg.belief_start, rover.home)
    assert home == pytest.approx(out, rel=0.05)
    assert rover.leg.duration_us == pytest.approx(1e6 * home / cruise, rel=0.05)   # RTL_SPEED 0 -> WP 0 -> cruise
    # taken out of AUTO on the way out, the rover's next GUIDED leg is at the parameters' speed
    rover = flying()
    rover.advance(100_000, 40.0)
    assert rover.set_mode(GUIDED)
    target = np.array(WAYPOINTS[1])
    _give(rover, gcs, gcs.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                                 target[0], target[1], 0, 0, 0, 0, 0, 0, 0, 0, 0), 41.0)
    assert rover.busy
    assert rover.leg.duration_us == pytest.approx(1e6 * math.dist(rover.belief, target) / cruise, rel=0.05)


def test_a_float_mission_item_with_current_2_is_a_guided_waypoint_as_ardupilot_converts_it():
    """GCS_Common.cpp handle_mission_item turns a MISSION_ITEM (float degrees) into a
    MISSION_ITEM_INT before anything else (AP_Mission::convert_MISSION_ITEM_to_MISSION_ITEM_INT),
    so current = 2 is the same guided waypoint: driven to in GUIDED, ACCEPTED; ERROR outside
    GUIDED; a latitude or longitude out of range INVALID_PARAM5_X / _PARAM6_Y, nothing driven.
    The SITL answered every one UNSUPPORTED and stayed where it was."""
    rover, wire = Rover(PAPER, seed=1), _Wire()
    rover.transports.append(wire)
    rover.start(0.0)
    gcs = _station()
    lat, lon = latlon(np.array(WAYPOINTS[0]), rover.origin)

    def waypoint(lat_deg, lon_deg, wall):
        _give(rover, gcs, gcs.mission_item_encode(1, 1, 0, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 2, 1, 0, 0, 0,
                                                  0, lat_deg, lon_deg, 0.0, M.MAV_MISSION_TYPE_MISSION), wall)
        ack = wire.of("MISSION_ACK")[-1]
        assert ack.target_system == 255
        return ack.type

    assert waypoint(lat, lon, 1.0) == M.MAV_MISSION_ERROR and rover.guided_target is None   # MANUAL: refused
    assert rover.set_mode(GUIDED)
    for bad, why in ((91.0, M.MAV_MISSION_INVALID_PARAM5_X), (math.nan, M.MAV_MISSION_INVALID_PARAM5_X)):
        assert waypoint(bad, lon, 1.1) == why and rover.guided_target is None
    assert waypoint(lat, 181.0, 1.2) == M.MAV_MISSION_INVALID_PARAM6_Y and rover.guided_target is None
    assert waypoint(lat, lon, 1.3) == M.MAV_MISSION_ACCEPTED
    # the point the float32 degrees name (within 0.4 m of the waypoint at this latitude)
    named = north_east(float(np.float32(lat)), float(np.float32(lon)), rover.origin)
    assert rover.guided_target == pytest.approx(named, abs=1e-9)
    assert rover.guided_target == pytest.approx(np.array(WAYPOINTS[0]), abs=0.4)
    assert rover.leg is not None and rover.leg.belief_end == pytest.approx(named, abs=1e-9)
