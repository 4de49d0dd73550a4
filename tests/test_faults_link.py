"""Link faults between the SITL and the service.

The SITL's Zenoh peer reaches the service only through a TCP proxy in this test, so the
link can be *stalled* (nothing forwarded, both directions: a radio fade) or *cut*
(every connection closed, new ones refused: the SITL's peer link is closed, then
reopened). Everything else is real: Zenoh sessions, MAVLink frames, the Service, the
lockstep SITL with ArduPilot's GCS failsafe.
"""

from __future__ import annotations

import json
import select
import socket
import threading
import time

import pytest
import zenoh
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from conftest import free_port, query_json, station_command, wait_until, zenoh_config
from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import new_mavlink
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


class LinkRig:
    """Service on session a (listens), SITL on session b (connects through the proxy)."""

    def __init__(self, tmp_path, steps: int, sitl_params=(), lockstep: bool = True, udp: tuple[str, ...] = (),
                 **cfg) -> None:
        self.endpoint_port = free_port()
        self.a = zenoh.open(zenoh_config(listen=(f"tcp/127.0.0.1:{self.endpoint_port}",)))
        self.proxy = TcpProxy(self.endpoint_port)
        conf = zenoh_config(connect=(f"tcp/127.0.0.1:{self.proxy.port}",))
        conf.insert_json5("scouting/gossip/enabled", "false")   # only ever through the proxy
        self.b = zenoh.open(conf)
        assert wait_until(lambda: list(self.b.info.peers_zid()), 10)
        self.config = ServiceConfig(vehicles=(1,), max_steps=steps, candidates=72,
                                    journal=str(tmp_path / "journal.db"), **cfg)
        self.sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=4, lockstep=lockstep, params=tuple(sitl_params),
                                                  udp=udp), session=self.b)
        self.targets: list[float] = []   # wall time of each SET_POSITION_TARGET the service put out
        self._parser = new_mavlink(0, 0)
        self._sub = self.a.declare_subscriber(keys.mavlink_in("robustloc", 1), self._on_in)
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

    def close(self) -> None:
        self._sub.undeclare()
        try:
            self.sitl.stop()
        finally:
            self.proxy.close()
            self.b.close()
            self.a.close()


@pytest.mark.parametrize("auto_resume", [True, False])
def test_heartbeat_lost_5s_service_stops_commanding_failsafe_holds_then_resumes(tmp_path, auto_resume):
    """A 5 s fade of the radio link (both directions): the rover's GCS failsafe (FS_GCS_ENABLE=1,
    FS_TIMEOUT 1.5 s, FS_ACTION Hold) holds it; the service marks the vehicle lost after 3 s,
    sends no target while lost, reports it (diagnostics, health). When the link is back, with
    ``auto_resume_after_own_failsafe`` it puts the rover in GUIDED again at once; without it
    (the default) the vehicle is paused by its operator and stays in HOLD until the mission
    API resumes it. Either way the mission finishes without losing a bearing."""
    steps = 10
    # no human ground station: the service's heartbeat feeds the rover's GCS failsafe (SYSID_MYGCS)
    rig = LinkRig(tmp_path, steps, sitl_params=(("FS_GCS_ENABLE", 1), ("FS_TIMEOUT", 1.5), ("FS_ACTION", 2),
                                                 ("SYSID_MYGCS", SERVICE_SYSTEM_ID)),
                  heartbeat_timeout=3.0, auto_resume_after_own_failsafe=auto_resume)
    diags: list[dict] = []
    dsub = rig.b.declare_subscriber(keys.diagnostics("robustloc"), lambda s: diags.append(
        json.loads(s.payload.to_bytes())))
    try:
        with Service(rig.config, session=rig.a) as svc:
            rig.sitl.start()
            assert wait_until(lambda: svc.core.vehicles[1].steps >= 4, 30)
            rig.proxy.stall()
            t0 = time.monotonic()
            # the rover: no GCS heartbeat for FS_TIMEOUT -> failsafe, HOLD
            assert wait_until(lambda: rig.sitl.state().failsafe and rig.sitl.state().mode == HOLD, 4)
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
        dsub.undeclare()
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


def test_an_operators_manual_then_guided_while_the_link_is_cut_stands_when_it_is_back(tmp_path):
    """The service's link to the rover is cut; meanwhile a ground station on the rover's own
    UDP link switches it to MANUAL and back to GUIDED (unheard by the service). Back, the
    rover is GUIDED and armed as the service left it, but Rover enters GUIDED stopped, with no
    destination: the rover, which reported the service's destination before, reports none,
    so the service takes it for its operator's and sends it nothing (it used to drive it on)."""
    udp = free_port("udp")
    rig = LinkRig(tmp_path, 0, lockstep=False, udp=(f"udpout:127.0.0.1:{udp}",))
    station = mavutil.mavlink_connection(f"udpin:127.0.0.1:{udp}", source_system=255, source_component=190)
    try:
        with Service(rig.config, session=rig.a) as svc:
            rig.sitl.start()
            assert station.wait_heartbeat(timeout=10)
            vs = svc.core.vehicles[1]
            # driven, and its destination reported (the SITL's SRn_EXT_STAT stream)
            assert wait_until(lambda: vs.steps >= 3 and svc.core.counters["mavlink.POSITION_TARGET_GLOBAL_INT"] > 0,
                              30), vs.to_dict(0.0)
            rig.proxy.cut()
            assert wait_until(lambda: vs.link == "lost", 25)
            station_command(station, mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MANUAL)
            station_command(station, mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
            rover = rig.sitl.state()
            assert rover.mode == GUIDED and rover.armed
            sent = len(rig.targets)
            rig.proxy.reopen()
            assert wait_until(lambda: vs.control == "paused-by-operator", 30), (vs.to_dict(0.0), svc.core.counters)
            assert "reports no destination" in vs.control_reason, vs.control_reason
            legs, t0 = rig.sitl.state().legs_completed, time.monotonic()
            while time.monotonic() - t0 < 3.0:   # the operator's GUIDED stands: nothing from the service
                rover = rig.sitl.state()
                assert (rover.mode, rover.armed, rover.legs_completed, rover.moving) == (GUIDED, True, legs, False)
                assert len(rig.targets) == sent
                time.sleep(0.05)
            health = query_json(rig.b, keys.service_queryable("robustloc", "health"))
            assert health["vehicles_paused_by_operator"] == [1]
            assert svc.core.counters["vehicle.destination_cleared"] == 1
    finally:
        station.close()
        rig.close()
