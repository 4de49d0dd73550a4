"""Link faults between the SITL and the service.

The SITL's Zenoh peer reaches the service only through a TCP proxy in this test, so the
link can be *stalled* (nothing forwarded, both directions: a radio fade) or *cut*
(every connection closed, new ones refused: the SITL's peer link is closed, then
reopened). Everything else is real: Zenoh sessions, MAVLink frames, the Service, the
lockstep SITL with ArduPilot's GCS failsafe.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import threading
import time
from typing import Any

import pytest
import zenoh
import zenoh.ext
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from conftest import free_port, query_json, station_command, wait_until, zenoh_config
from robustloc.bridges import keys, mavlink_link
from robustloc.bridges.mavlink_link import new_mavlink
from robustloc.bridges.messages import Bearing
from robustloc.service.config import SERVICE_SYSTEM_ID, ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal
from robustloc.sim.ardupilot import GUIDED, HOLD, MANUAL
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

PAPER = load_scenario("paper-2016")


class TcpProxy:
    """127.0.0.1:<port> -> upstream, with stall() / resume() and cut() / reopen()."""

    def __init__(self, upstream_port: int) -> None:
        self.port = free_port()
        self.upstream = ("127.0.0.1", upstream_port)
        self._running = threading.Event()
        self._running.set()
        self._flowing = threading.Event()
        self._flowing.set()
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self._server: socket.socket | None = None
        self.connections = 0
        self.reopen()

    def reopen(self) -> None:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", self.port))
        srv.listen(8)
        self._server = srv
        threading.Thread(target=self._accept, args=(srv,), daemon=True).start()

    def _accept(self, srv: socket.socket) -> None:
        while True:
            try:
                client, _ = srv.accept()
            except OSError:
                return
            if self._server is not srv:   # accepted just as the proxy was cut: refuse it
                client.close()
                return
            try:
                up = socket.create_connection(self.upstream, timeout=2)
            except OSError:
                client.close()
                continue
            # the 2 s are the connect's only: bounding each sendall too would cut a link whose far
            # end reads nothing for 2 s (a service slowed by a loaded machine), where a real link
            # holds the data back (TCP's back-pressure); only cut() cuts
            up.settimeout(None)
            with self._lock:
                self._socks += [client, up]
                self.connections += 1
            for a, b in ((client, up), (up, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                self._flowing.wait()
                r, _, _ = select.select([src], [], [], 0.05)
                if not r or not self._flowing.is_set():
                    continue
                data = src.recv(65536)
                if not data:
                    break
                dst.sendall(data)
        except (OSError, ValueError):
            pass
        finally:
            for s in (src, dst):
                try:
                    s.close()
                except OSError:
                    pass

    def stall(self) -> None:
        self._flowing.clear()

    def resume(self) -> None:
        self._flowing.set()

    def cut(self) -> None:
        """Close every connection and refuse new ones until reopen()."""
        if self._server is not None:
            srv, self._server = self._server, None
            try:
                srv.shutdown(socket.SHUT_RDWR)   # wakes the accept() blocked in another thread
            except OSError:
                pass
            srv.close()
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    def close(self) -> None:
        self.resume()
        self.cut()


def station_rig(tmp_path) -> tuple["LinkRig", Any]:
    """A realtime :class:`LinkRig` whose rover also has a ground station of its own (system
    255, a pymavlink connection) on its UDP link."""
    udp = free_port("udp")
    rig = LinkRig(tmp_path, 0, lockstep=False, udp=(f"udpout:127.0.0.1:{udp}",))
    return rig, mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp}", source_system=255, source_component=190)


class LinkRig:
    """Service on session a (listens), SITL on session b (connects through the proxy)."""

    def __init__(self, tmp_path, steps: int, sitl_params=(), lockstep: bool = True, udp: tuple[str, ...] = (),
                 lease_ms: int | None = None, **cfg) -> None:
        self.endpoint_port = free_port()
        conf_a = zenoh_config(listen=(f"tcp/127.0.0.1:{self.endpoint_port}",))
        self.proxy = TcpProxy(self.endpoint_port)
        conf = zenoh_config(connect=(f"tcp/127.0.0.1:{self.proxy.port}",))
        conf.insert_json5("scouting/gossip/enabled", "false")   # only ever through the proxy
        if lease_ms is not None:   # a stall longer than the lease closes the transport
            for c in (conf_a, conf):
                c.insert_json5("transport/link/tx/lease", str(lease_ms))
        self.a = zenoh.open(conf_a)
        self.b = zenoh.open(conf)
        assert wait_until(lambda: list(self.b.info.peers_zid()), 10)
        self.config = ServiceConfig(vehicles=(1,), max_steps=steps, candidates=72,
                                    journal=str(tmp_path / "journal.db"), **cfg)
        self.sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=4, lockstep=lockstep, params=tuple(sitl_params),
                                                  udp=udp), session=self.b)
        self.targets: list[float] = []   # wall time of each SET_POSITION_TARGET the service put out
        self._parser = new_mavlink(0, 0)
        self._sub = self.a.declare_subscriber(keys.mavlink_in("robustloc", 1), self._on_in)
        self._diag_subs: list = []
        self.truth: list[dict] = []
        self.sitl.add_truth_sink(lambda p: self.truth.append(json.loads(p)))

    def _on_in(self, sample) -> None:
        try:
            msgs = self._parser.parse_buffer(sample.payload.to_bytes()) or []
        except Exception:  # noqa: BLE001 - a sniffer; the link counts bad frames itself
            return
        for m in msgs:
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self.targets.append(time.monotonic())

    def diagnostics(self, session: zenoh.Session) -> list[dict]:
        """The service's diagnostics messages as ``session`` hears them, from now (the list
        fills as they come; its subscriber is undeclared by :meth:`close`)."""
        got: list[dict] = []
        self._diag_subs.append(session.declare_subscriber(keys.diagnostics("robustloc"), lambda s: got.append(
            json.loads(s.payload.to_bytes()))))
        return got

    def close(self) -> None:
        for sub in self._diag_subs:
            sub.undeclare()
        self._sub.undeclare()
        try:
            self.sitl.stop()
        finally:
            self.proxy.close()
            self.b.close()
            self.a.close()


def test_the_proxy_holds_back_the_data_of_a_far_end_that_reads_slowly_and_cuts_only_when_told():
    """The rig itself: a far end that reads nothing for 3 s (a service a loaded machine slows,
    with a burst of frames coming back after an outage) holds the data back, as a TCP link
    does; every byte arrives, in order, on the one connection. A link the proxy cut by itself
    would be a fault no test asked for: its gets in flight end with no reply, and the
    session has no peer until it reconnects."""
    with socket.create_server(("127.0.0.1", 0)) as srv:
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # small: the proxy's sends must wait
        proxy = TcpProxy(srv.getsockname()[1])
        client = socket.create_connection(("127.0.0.1", proxy.port), timeout=10)
        far = None
        try:
            far, _ = srv.accept()
            far.settimeout(10)
            data = os.urandom(16 << 20)   # more than the path's socket buffers hold
            sender = threading.Thread(target=client.sendall, args=(data,), daemon=True)
            sender.start()
            time.sleep(3.0)   # the far end reads nothing for 3 s: the scenario, not a wait
            got = bytearray()
            while len(got) < len(data) and (chunk := far.recv(1 << 20)):
                got += chunk
            sender.join(10)
            assert len(got) == len(data) and got == data, f"{len(got)} of {len(data)} bytes came through"
            assert proxy.connections == 1
        finally:
            for s in (client, far):
                if s is not None:
                    s.close()
            proxy.close()


@pytest.mark.parametrize("auto_resume", [True, False])
def test_heartbeat_lost_5s_service_stops_commanding_failsafe_holds_then_resumes(tmp_path, auto_resume):
    """A 5 s fade of the radio link (both directions): the rover's GCS failsafe (FS_GCS_ENABLE=1,
    FS_TIMEOUT 2.5 s, FS_ACTION Hold) holds it; the service marks the vehicle lost after 3 s,
    sends no target while lost, reports it (diagnostics, health). When the link is back, with
    ``auto_resume_after_own_failsafe`` it puts the rover in GUIDED again at once; without it
    (the default) the vehicle is paused by its operator and stays in HOLD until the mission
    API resumes it. Either way the mission finishes without losing a bearing."""
    steps = 10
    # no human ground station: the service's heartbeat feeds the rover's GCS failsafe (SYSID_MYGCS)
    # FS_TIMEOUT 2.5 s against the service's 1 Hz heartbeat: at 1.5 s (Rover's default) a
    # heartbeat 0.5 s late on a loaded machine set the failsafe off before the fade began
    rig = LinkRig(tmp_path, steps, sitl_params=(("FS_GCS_ENABLE", 1), ("FS_TIMEOUT", 2.5), ("FS_ACTION", 2),
                                                 ("SYSID_MYGCS", SERVICE_SYSTEM_ID)),
                  heartbeat_timeout=3.0, auto_resume_after_own_failsafe=auto_resume)
    diags = rig.diagnostics(rig.b)
    try:
        with Service(rig.config, session=rig.a) as svc:
            rig.sitl.start()
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 4, 30)
            rig.proxy.stall()
            t0 = time.monotonic()
            # the rover: no GCS heartbeat for FS_TIMEOUT -> failsafe, HOLD
            assert wait_until(lambda: rig.sitl.state().failsafe and rig.sitl.state().mode == HOLD, 5)
            held_at = rig.sitl.state()
            # the service: no vehicle heartbeat for heartbeat_timeout -> lost, commanding stopped
            assert wait_until(lambda: svc.core.vehicles[1].link == "lost", 5)
            t_lost = time.monotonic()
            # lost = last heartbeat (0..1 s before the stall, they come at 1 Hz) + 3 s, plus a tick
            assert 1.9 <= t_lost - t0 <= 4.5
            assert svc.core.health(worker_alive=True)["vehicles_lost"] == [1]
            n_targets = len(rig.targets)
            time.sleep(max(0.0, t0 + 5.0 - time.monotonic()))   # the fault lasts 5 s: a scenario, not a wait
            assert len(rig.targets) == n_targets, "the service commanded a lost vehicle"
            assert rig.sitl.state().true == held_at.true and rig.sitl.state().mode == HOLD
            rig.proxy.resume()
            if not auto_resume:
                assert wait_until(lambda: svc.core.vehicles[1].control == "paused-by-operator", 10)
                n_commands = (len(rig.targets), svc.core.counters["command.set_mode"], svc.core.counters["command.arm"])
                held = time.monotonic()
                while time.monotonic() - held < 3.0:   # nothing may come from the service meanwhile
                    assert rig.sitl.state().mode == HOLD
                    assert (len(rig.targets), svc.core.counters["command.set_mode"],
                            svc.core.counters["command.arm"]) == n_commands
                    time.sleep(0.05)
                assert svc.core.health(worker_alive=True)["vehicles_paused_by_operator"] == [1]
                reply = query_json(rig.b, keys.service_queryable("robustloc", "mission"),
                                   {"command": "resume", "vehicle": 1})
                assert reply["ok"] and reply["mission"]["paused_by_operator"] == {}
            # heartbeats the rover sent during the stall arrive first, the oldest still saying
            # GUIDED (before its failsafe): the service may take the link as ready on one of
            # them, then sees HOLD in the next and re-configures; what must hold is that it
            # ends ready with the rover back in GUIDED, out of failsafe
            assert wait_until(lambda: svc.core.vehicles[1].link == "ready" and rig.sitl.state().mode == GUIDED
                              and not rig.sitl.state().failsafe, 10)
            assert svc.wait(timeout=60)
            state = svc.core.state()
        counters = state["counters"]
    finally:
        rig.close()
    assert counters["vehicle.heartbeat_lost"] == 1 and counters["vehicle.heartbeat_back"] == 1
    assert any("heartbeat lost" in r["reason"] for d in diags for r in d["last_rejections"])
    assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: steps}
    with Journal(tmp_path / "journal.db") as j:
        bearings = [e.payload for e in j.events(("bearing",))]
    arrivals = [r for r in rig.truth if "bearing" in r]   # the arming look and each arrival
    assert len(bearings) == len(arrivals) and sum(b["completes_step"] for b in bearings) == steps


def test_sitl_zenoh_peer_closed_and_reopened_link_recovers_without_service_restart(tmp_path):
    """The SITL's peer link is closed (every TCP connection reset, reconnects refused) for
    2 s mid-mission, then reopened: Zenoh reconnects by itself, bearings taken meanwhile come
    back from the publisher's cache, the same Service finishes the mission."""
    steps = 10
    rig = LinkRig(tmp_path, steps, arrival_timeout=1.0)
    try:
        with Service(rig.config, session=rig.a) as svc:
            rig.sitl.start()
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 4, 30)
            connections = rig.proxy.connections
            rig.proxy.cut()
            # a reset connection is usually seen at once; at worst the 10 s Zenoh lease expires
            assert wait_until(lambda: not list(rig.b.info.peers_zid()), 25), "the peer link did not close"
            cut_at = time.monotonic()
            while time.monotonic() - cut_at < 2.0:   # the outage lasts 2 s
                time.sleep(0.05)
            rig.proxy.reopen()
            assert wait_until(lambda: list(rig.b.info.peers_zid()), 20), "zenoh did not reconnect"
            assert rig.proxy.connections > connections
            assert svc.wait(timeout=60), "mission did not finish after the link came back"
            state = svc.core.state()
            assert svc.error is None
    finally:
        rig.close()
    assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: steps}
    with Journal(tmp_path / "journal.db") as j:
        bearings = [(e.payload["time"], e.payload["azimuth"]) for e in j.events(("bearing",))]
    arrivals = [r for r in rig.truth if "bearing" in r]   # the arming look and each arrival
    assert len(bearings) == len(set(bearings)) == len(arrivals)   # none lost, none twice


@pytest.mark.parametrize("cache", [None, 1])
def test_an_operators_manual_then_guided_while_the_link_is_cut_stands_when_it_is_back(tmp_path, monkeypatch, cache):
    """The service's link to the rover is cut; meanwhile a ground station on the rover's own
    UDP link switches it to MANUAL and back to GUIDED. Back, the rover is GUIDED and armed as
    the service left it. Its frames of the cut come back from its cache, so the service sees
    the MANUAL and the vehicle is its operator's. With a cache of one frame they are lost
    (unheard, as from a bridge that caches nothing), but Rover enters GUIDED stopped, with no
    destination: the rover, which reported the service's destination before, reports none,
    so the service takes it for its operator's too and sends it nothing (it used to drive it on)."""
    if cache is not None:
        monkeypatch.setattr(mavlink_link, "OUT_CACHE", cache)
    rig, station = station_rig(tmp_path)
    try:
        with Service(rig.config, session=rig.a) as svc:
            rig.sitl.start()
            assert station.wait_heartbeat(timeout=10)
            vs = svc.core.vehicles[1]
            # driven, and its destination reported (the SITL's SRn_EXT_STAT stream)
            assert wait_until(lambda: vs.steps >= 3 and svc.core.counters["mavlink.POSITION_TARGET_GLOBAL_INT"] > 0,
                              30), vs.to_dict(0.0, None)
            rig.proxy.cut()
            assert wait_until(lambda: vs.link == "lost", 25)
            station_command(station, mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL)
            # its MANUAL heartbeat out before the GUIDED (a human's two modes seconds apart; two
            # handled together show in one heartbeat, as Rover's: tests/test_station_ways.py)
            assert wait_until(lambda: rig.sitl.state().mode == MANUAL and not rig.sitl.rover.heartbeat_pushed, 5)
            # GUIDED again, until the rover is in it (a retried MANUAL's late ack may pass for it)
            assert wait_until(lambda: (station_command(station, mavlink2.MAV_CMD_DO_SET_MODE,
                                                       mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED),
                                       wait_until(lambda: rig.sitl.state().mode == GUIDED, 2))[1], 20)
            rover = rig.sitl.state()
            assert rover.mode == GUIDED and rover.armed
            sent = len(rig.targets)
            rig.proxy.reopen()
            assert wait_until(lambda: vs.control == "paused-by-operator", 30), (vs.to_dict(0.0, None), svc.core.counters)
            if cache is None:
                assert "left GUIDED/armed (mode 0, armed True)" in vs.control_reason, vs.control_reason
            else:
                assert "reports no destination" in vs.control_reason, vs.control_reason
            legs, t0 = rig.sitl.state().legs_completed, time.monotonic()
            while time.monotonic() - t0 < 3.0:   # the operator's GUIDED stands: nothing from the service
                rover = rig.sitl.state()
                assert (rover.mode, rover.armed, rover.legs_completed, rover.moving) == (GUIDED, True, legs, False), \
                    {k: n for k, n in svc.core.counters.items() if k.startswith(("command.", "vehicle.", "mavlink.late"))}
                assert len(rig.targets) == sent
                time.sleep(0.05)
            health = query_json(rig.b, keys.service_queryable("robustloc", "health"))
            assert health["vehicles_paused_by_operator"] == [1]
            assert svc.core.counters["vehicle.destination_cleared"] == (cache is not None)
            assert (svc.links[1].stats["missed"] > 0) == (cache is not None)
    finally:
        station.close()
        rig.close()


STALL_STEPS = 6


def _stall_past_the_lease_mid_leg(tmp_path, **cfg) -> tuple[dict, dict, int, list[str], list, list[dict]]:
    """The SITL's link stalls (both directions) for 5 s while the rover drives a 1.5 s leg,
    with a 1.5 s Zenoh lease: the transport closes and what it had queued is dropped; the
    rover arrives and takes its bearing in the stall. The mission then runs to its end
    (STALL_STEPS). Returns the service's state and health at the end, the frames of
    ``mavlink/out`` it missed, the reasons of its refusals on diagnostics, the journal's
    odometry and bearing events (kind, payload) and the truth records of each bearing."""
    steps, r = STALL_STEPS, PAPER.step
    leg_s = 1.5
    rig = LinkRig(tmp_path, steps, sitl_params=(("WP_SPEED", r / leg_s),), lockstep=False, lease_ms=1500,
                  heartbeat_timeout=3.0, arrival_timeout=30.0, **cfg)
    diags = rig.diagnostics(rig.a)
    try:
        with Service(rig.config, session=rig.a) as svc:
            rig.sitl.start()
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 2, 30)
            legs = rig.sitl.state().legs_completed
            # mid-leg: the service's target reached the rover, its arrival is ahead
            assert wait_until(lambda: rig.sitl.state().moving and rig.sitl.state().legs_completed == legs, 10)
            rig.proxy.stall()
            t0 = time.monotonic()
            assert wait_until(lambda: rig.sitl.state().legs_completed > legs, 2 * leg_s + 1), "no arrival in the stall"
            assert wait_until(lambda: not list(rig.b.info.peers_zid()), 10), "the transport did not close"
            assert wait_until(lambda: svc.core.vehicles[1].link == "lost", 5)
            time.sleep(max(0.0, t0 + 5.0 - time.monotonic()))   # the stall lasts 5 s: a scenario, not a wait
            rig.proxy.resume()
            assert svc.wait(timeout=60), "mission did not finish after the link came back"
            state = svc.core.state()
            health = svc.core.health(worker_alive=True)
            missed = svc.links[1].stats.get("missed", 0)
    finally:
        rig.close()
    with Journal(tmp_path / "journal.db") as j:
        events = [(e.kind, e.payload) for e in j.events(("odometry", "bearing"))]
    refusals = [x["reason"] for d in diags for x in d["last_rejections"]]
    return state, health, missed, refusals, events, [x for x in rig.truth if "bearing" in x]


def test_a_stall_past_the_zenoh_lease_mid_leg_the_arrival_bearing_completes_its_step_on_its_pose(tmp_path):
    """The stall above: when the link is back, the bearing comes back from the sensor's
    publisher cache and the arrival's telemetry from the MAVLink publisher's, so the bearing
    completes its step on a pose of its own, at the arrival. Without the telemetry the
    bearing went onto the pose before the stall (2 s of driving away), did not complete the
    step, the service re-planned after ``bearing_timeout`` and one odometry factor spanned
    two steps."""
    state, _health, missed, _refusals, events, arrivals = _stall_past_the_lease_mid_leg(tmp_path)
    steps, r = STALL_STEPS, PAPER.step
    assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: steps}
    assert missed == 0
    counters = state["counters"]
    assert counters.get("rejected.mission", 0) == 0, "the service waited for a bearing it had, then re-planned"
    bearings = [p for k, p in events if k == "bearing"]
    assert len(bearings) == len(arrivals) == steps + 1   # the arming look and each arrival
    assert [b["completes_step"] for b in bearings] == [False] + [True] * steps
    odometry = [p for k, p in events if k == "odometry"]
    # one pose per arrival, at its bearing's time, each one step from the last
    assert [o["time"] for o in odometry] == [b["time"] for b in bearings[1:]]
    assert [b["pose_index"] for b in bearings] == list(range(steps + 1))
    for o in odometry:
        assert 0.5 * r < math.hypot(*o["displacement"]) < 1.5 * r, o


class PlainOutPublisher:
    """``mavlink/out`` as a foreign bridge publishes it: a plain Zenoh publisher, no cache to
    recover from, no stamp to tell a late frame by (for :class:`mavlink_link.OutPublisher`)."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._publisher = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM)

    def put(self, frame: bytes) -> None:
        self._publisher.put(frame)

    def undeclare(self) -> None:
        self._publisher.undeclare()


def test_a_stall_past_the_lease_through_a_bridge_without_a_cache_refuses_the_bearing_of_the_gap(tmp_path, monkeypatch):
    """The stall above, the rover's ``mavlink/out`` a plain publisher (a foreign bridge's): the
    telemetry of the stall is lost for good, the bearing taken at the arrival in it comes
    back from the sensor's cache. Its time falls in a gap of the telemetry: it is refused
    (counted, a reason on diagnostics, a health line), not put on the pose before the stall
    (where it went, 1.5 s of driving away, as a bearing of that pose); every bearing journaled
    has a pose of its own at its time, and the mission goes on to its end."""
    monkeypatch.setattr(mavlink_link, "OutPublisher", PlainOutPublisher)
    state, health, _missed, refusals, events, arrivals = _stall_past_the_lease_mid_leg(tmp_path, bearing_timeout=2.0)
    steps = STALL_STEPS
    assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: steps}
    counters = state["counters"]
    assert counters.get("bearing.in_telemetry_gap", 0) == 1, \
        {k: n for k, n in counters.items() if k.startswith("bearing")}
    assert "vehicle 1: 1 bearing(s) refused, stamped in a gap of its telemetry (its frames lost on the way)" \
        in health["reasons"]
    gap = [r for r in refusals if "gap of its telemetry" in r]
    bearings = [p for k, p in events if k == "bearing"]
    refused = [x for x in arrivals if x["time"] not in {b["time"] for b in bearings}]
    assert len(refused) == 1 and gap and f"timestamp {refused[0]['time']:.3f} s" in gap[0], (refused, gap)
    assert len(bearings) == steps + 1 and [b["completes_step"] for b in bearings] == [False] + [True] * steps
    odometry = [p for k, p in events if k == "odometry"]
    # a pose of its own for each bearing, at its time (the one of the gap sat on the pose before it)
    assert [o["time"] for o in odometry] == [b["time"] for b in bearings[1:]]
    assert [b["pose_index"] for b in bearings] == list(range(steps + 1))


def test_bearings_lost_past_the_sensors_cache_are_counted_and_named_by_health(tmp_path):
    """A sensor whose cache holds 4 bearings publishes 10 while its link is stalled past
    Zenoh's lease: the 4 newest come back, the 6 others cannot. The service counts them
    (``bearing.missed``), says so on diagnostics, and health names the vehicle; they are not
    refused bearings."""
    rig = LinkRig(tmp_path, 5, lease_ms=1500)   # the SITL is not started: only this sensor publishes
    diags = rig.diagnostics(rig.a)
    pub = None
    try:
        with Service(rig.config, session=rig.a) as svc:
            pub = zenoh.ext.declare_advanced_publisher(
                rig.b, keys.bearing("robustloc", 1), cache=zenoh.ext.CacheConfig(4),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=0.5), publisher_detection=True)

            def put(seq: int) -> None:
                pub.put(Bearing(vehicle=1, time=1.0 + seq, azimuth=0.5, frame="world", sigma=0.05, seq=seq).to_bytes())

            counters = svc.core.counters
            put(0)   # the service's subscriber asks late publishers for their history: not lost
            assert wait_until(lambda: counters["bearing.before_position"] == 1, 10)
            rig.proxy.stall()
            assert wait_until(lambda: not list(rig.b.info.peers_zid()), 10), "the transport did not close"
            for seq in range(1, 11):
                put(seq)
            rig.proxy.resume()
            assert wait_until(lambda: counters["bearing.missed"] == 6, 20), dict(counters)
            assert wait_until(lambda: counters["bearing.before_position"] == 1 + 4, 10), dict(counters)
            health = svc.core.health(worker_alive=True)
            refused = counters["rejected.bearing"]
    finally:
        if pub is not None:
            pub.undeclare()
        rig.close()
    assert health["status"] == "degraded"
    assert "vehicle 1: 6 bearing(s) lost in transit (no longer in its sensor's cache)" in health["reasons"]
    assert refused == 0
    assert any("6 bearing(s) lost in transit" in r["reason"] for d in diags for r in d["last_rejections"])
