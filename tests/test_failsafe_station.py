"""``auto_resume_after_own_failsafe`` over the real thing, with the frames of an outage lost as
a radio fade loses them: the SITL rover speaks UDP, through a fading UDP hop, to the UDP bridge
(``UdpRouter``, the vehicle side on Zenoh, as for a real ArduPilot); the service is in process
on a Zenoh session on ``tcp/127.0.0.1``; a ground station (system 255, pymavlink's codec) is on
the rover's own UDP link, which does not fade.

- A station's HOLD while the service's link is down is the human's: the service hears none of
  it (the station's COMMAND_ACK went out during the fade), and the rover's HOLD, armed, seen
  just after its link came back, is no failsafe the vehicle said it had: paused by its
  operator, with the reason, whatever the setting.
- The rover's own GCS failsafe for the service's link (``SYSID_MYGCS`` = the service's id):
  its "GCS Failsafe" is lost in the fade, and its "GCS Failsafe Cleared", sent once the
  service's heartbeat reaches it again, says it: taken back, GUIDED again.
- The words are not enough: the service reads SYSID_MYGCS and FS_ACTION (PARAM_REQUEST_READ)
  once the link is up. A GCS failsafe that watches the station's heartbeat (SYSID_MYGCS 255)
  is of the station's link; a mode that FS_ACTION does not enter (RTL, FS_ACTION Hold) was set
  by a human during the outage: either way paused by its operator, with the reason."""

from __future__ import annotations

import select
import socket
import threading
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import free_port, open_zenoh_pair, query_json, station_command, wait_until
from robustloc.bridges import keys
from robustloc.bridges.autopilot import GUIDED, HOLD, RTL
from robustloc.bridges.router import UdpRouter
from robustloc.bridges.zenoh_session import declare_bearing_publisher
from robustloc.service.config import SERVICE_SYSTEM_ID, ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.failsafe_watch import NOT_RESUMED
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

PAPER = load_scenario("paper-2016")
HEARTBEAT_TIMEOUT = 3.0


class UdpFade:
    """A UDP hop 127.0.0.1:<port> -> ``upstream`` and back (replies go to the last sender):
    :meth:`fade` drops every datagram both ways until :meth:`restore`, as a radio fade does
    (nothing is queued: what is sent meanwhile is gone)."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream = ("127.0.0.1", upstream_port)
        self.near = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.near.bind(("127.0.0.1", 0))
        self.port = self.near.getsockname()[1]
        self.far = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.far.bind(("127.0.0.1", 0))
        self.faded = threading.Event()
        self.dropped = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._peer: tuple[str, int] | None = None
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.near, self.far], [], [], 0.05)
            with self._lock:
                for sock in ready:
                    try:
                        data, addr = sock.recvfrom(65536)
                    except BlockingIOError:   # drained by restore()
                        continue
                    except OSError:
                        return
                    if sock is self.near:
                        self._peer = addr
                    if self.faded.is_set():
                        self.dropped += 1
                        continue
                    try:
                        if sock is self.near:
                            self.far.sendto(data, self.upstream)
                        elif self._peer is not None:
                            self.near.sendto(data, self._peer)
                    except OSError:
                        pass

    def fade(self) -> None:
        self.faded.set()

    def restore(self) -> None:
        """The fade ends: what queued on the hop's sockets meanwhile (sent during the fade, not
        read yet) is dropped too, then datagrams pass again."""
        with self._lock:
            for sock in (self.near, self.far):
                sock.setblocking(False)
                try:
                    while True:
                        sock.recvfrom(65536)
                        self.dropped += 1
                except (BlockingIOError, OSError):
                    pass
            self.faded.clear()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.near.close()
        self.far.close()


class FadeRig:
    """Rover (UDP) -> :class:`UdpFade` -> UdpRouter (Zenoh session b) -> service (session a);
    a station (system 255) on the rover's own UDP link."""

    def __init__(self, tmp_path, sitl_params=(), **cfg) -> None:
        bridge_port, station_port = free_port("udp"), free_port("udp")
        self.pair = open_zenoh_pair()
        self.hop = UdpFade(bridge_port)
        self.bridge = UdpRouter(self.pair.b, 1, f"udpin:127.0.0.1:{bridge_port}", endpoint_role="vehicle")
        self.sitl = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=7, lockstep=False, params=tuple(sitl_params), udp=(
            f"udpout:127.0.0.1:{self.hop.port}", f"udpout:127.0.0.1:{station_port}")))
        # the goniometer's bearings on Zenoh (a sensor link of its own, which does not fade)
        self.bearings = declare_bearing_publisher(self.pair.b, keys.bearing("robustloc", 1))
        self.sitl.rover.bearing_sinks.append(lambda r: self.bearings.put(r.to_message().to_bytes()))
        self.station = mavutil.mavlink_connection(f"udpin:127.0.0.1:{station_port}", source_system=255,
                                                  source_component=190)
        self.config = ServiceConfig(vehicles=(1,), max_steps=400, candidates=36, journal=str(tmp_path / "j.db"),
                                    heartbeat_timeout=HEARTBEAT_TIMEOUT, **cfg)

    def close(self) -> None:
        try:
            self.sitl.stop()
        finally:
            self.bridge.stop()
            self.bearings.undeclare()
            self.station.close()
            self.hop.close()
            self.pair.b.close()
            self.pair.a.close()


def _faded_until_lost(rig: FadeRig, svc: Service) -> None:
    """Driven a few steps, then the hop fades until the service has lost the vehicle."""
    assert wait_until(lambda: svc.core.vehicles[1].steps >= 2, 60), svc.core.vehicles[1]
    assert rig.sitl.state().mode == GUIDED and rig.sitl.state().armed
    rig.hop.fade()
    assert wait_until(lambda: svc.core.vehicles[1].link == "lost", HEARTBEAT_TIMEOUT + 10)


@pytest.mark.parametrize("auto_resume", [True, False])
def test_a_stations_hold_while_the_services_link_is_down_is_the_humans(tmp_path, auto_resume):
    rig = FadeRig(tmp_path, auto_resume_after_own_failsafe=auto_resume)
    try:
        with rig.bridge, Service(rig.config, session=rig.pair.a) as svc:
            rig.sitl.start()
            assert rig.station.wait_heartbeat(timeout=10)
            _faded_until_lost(rig, svc)
            # MAVProxy's `mode HOLD` on the station's own link, while the service hears nothing
            station_command(rig.station, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
            assert rig.sitl.state().mode == HOLD and rig.sitl.state().armed and not rig.sitl.state().failsafe
            acks = svc.core.counters["mavlink.ack_for_other"]
            rig.hop.restore()
            vs = svc.core.vehicles[1]
            assert wait_until(lambda: vs.control == "paused-by-operator", 2 * HEARTBEAT_TIMEOUT + 10), \
                (vs.link, vs.control, rig.sitl.state())
            assert svc.core.counters["mavlink.ack_for_other"] == acks   # the station's ack was lost in the fade
            why = vs.control_reason
            assert why.startswith("left GUIDED/armed (mode 4, armed True) without a command of the service while "
                                  "its link was lost"), why
            if auto_resume:
                assert "not resumed (auto_resume_after_own_failsafe)" in why and "GCS Failsafe" in why, why
            n_modes = svc.core.counters["command.set_mode"]
            held = time.monotonic()
            while time.monotonic() - held < 3.0:   # the human's HOLD stands: nothing comes from the service
                assert rig.sitl.state().mode == HOLD, rig.sitl.state()
                assert svc.core.counters["command.set_mode"] == n_modes
                time.sleep(0.05)
            health = svc.core.health(worker_alive=True)
            assert health["vehicles_paused_by_operator"] == [1]
            assert health["not_resumed"] == ({1: why.partition(NOT_RESUMED)[2]} if auto_resume else {}), health
            assert svc.core.mission_status()["paused_by_operator"] == {1: why}
    finally:
        rig.close()


def test_the_rovers_own_gcs_failsafe_for_the_services_link_is_resumed(tmp_path):
    """No station drives it; the rover's GCS failsafe watches the service's heartbeat."""
    params = (("FS_GCS_ENABLE", 1), ("SYSID_MYGCS", SERVICE_SYSTEM_ID), ("FS_TIMEOUT", 2.5), ("FS_ACTION", 2))
    rig = FadeRig(tmp_path, params, auto_resume_after_own_failsafe=True)
    try:
        with rig.bridge, Service(rig.config, session=rig.pair.a) as svc:
            rig.sitl.start()
            _faded_until_lost(rig, svc)
            assert wait_until(lambda: rig.sitl.state().failsafe and rig.sitl.state().mode == HOLD, 10)
            legs = rig.sitl.state().legs_completed
            rig.hop.restore()
            vs = svc.core.vehicles[1]
            assert wait_until(lambda: rig.sitl.state().mode == GUIDED and vs.link == "ready",
                              2 * HEARTBEAT_TIMEOUT + 10), (vs.link, vs.control, vs.control_reason, rig.sitl.state())
            assert vs.control == "service" and not rig.sitl.state().failsafe
            assert svc.core.counters["vehicle.paused_by_operator"] == 0
            assert wait_until(lambda: rig.sitl.state().legs_completed >= legs + 1, 60), rig.sitl.state()
    finally:
        rig.close()


class StationHeartbeat:
    """The station's heartbeat at 2 Hz on its own link while :attr:`beating` is set (MAVProxy's)."""

    def __init__(self, station) -> None:
        self.station, self.beating, self._stop = station, threading.Event(), threading.Event()
        self.beating.set()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            if self.beating.is_set():
                self.station.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


def _paused_with(rig: FadeRig, svc: Service, want: str) -> None:
    """Paused by its operator once its link is back, the reason ending in ``want``; nothing sent."""
    vs = svc.core.vehicles[1]
    assert wait_until(lambda: vs.control == "paused-by-operator", 2 * HEARTBEAT_TIMEOUT + 10), \
        (vs.link, vs.control, vs.control_reason, rig.sitl.state())
    assert vs.control_reason.endswith(NOT_RESUMED + want), vs.control_reason
    assert svc.core.health(worker_alive=True)["not_resumed"] == {1: want}
    mode, n_modes, held = rig.sitl.state().mode, svc.core.counters["command.set_mode"], time.monotonic()
    while time.monotonic() - held < 2.0:   # the human's mode stands
        assert rig.sitl.state().mode == mode and svc.core.counters["command.set_mode"] == n_modes
        time.sleep(0.05)


def test_a_gcs_failsafe_watching_the_stations_heartbeat_is_not_the_services(tmp_path):
    """SYSID_MYGCS 255: the station's heartbeat stops with the fade, the rover holds; the station
    beats again, and its "GCS Failsafe Cleared" reaches the service: the words are of the
    station's link, read from the rover itself, so the HOLD is the human's."""
    params = (("FS_GCS_ENABLE", 1), ("SYSID_MYGCS", 255), ("FS_TIMEOUT", 2.5), ("FS_ACTION", 2))
    rig = FadeRig(tmp_path, params, auto_resume_after_own_failsafe=True)
    beat = StationHeartbeat(rig.station)
    try:
        with rig.bridge, Service(rig.config, session=rig.pair.a) as svc:
            rig.sitl.start()
            assert rig.station.wait_heartbeat(timeout=10)   # (its link's address, for the station's heartbeat)
            vs = svc.core.vehicles[1]
            assert wait_until(lambda: (vs.failsafe.station, vs.failsafe.action) == (255, 2), 30), vs
            assert wait_until(lambda: rig.sitl.rover.gcs_last_seen is not None, 10)
            _faded_until_lost(rig, svc)
            beat.beating.clear()
            assert wait_until(lambda: rig.sitl.state().failsafe and rig.sitl.state().mode == HOLD, 10), rig.sitl.state()
            statustexts = svc.core.counters["mavlink.STATUSTEXT"]
            rig.hop.restore()
            beat.beating.set()
            _paused_with(rig, svc, "its GCS failsafe watches system 255 (SYSID_MYGCS), not the service's "
                                   f"{SERVICE_SYSTEM_ID}: another station's link")
            assert vs.failsafe.gcs_said is not None and svc.core.counters["mavlink.STATUSTEXT"] > statustexts
            assert not rig.sitl.state().failsafe   # cleared by the station's heartbeat
    finally:
        beat.close()
        rig.close()


def test_a_mode_its_fs_action_does_not_enter_was_a_humans_during_the_outage(tmp_path):
    """SYSID_MYGCS = the service's, FS_ACTION 2 (Hold): the rover holds; a station's RTL on its
    own link while the service hears nothing; "GCS Failsafe Cleared" after: RTL is no mode of
    its failsafe, the human's."""
    params = (("FS_GCS_ENABLE", 1), ("SYSID_MYGCS", SERVICE_SYSTEM_ID), ("FS_TIMEOUT", 2.5), ("FS_ACTION", 2))
    rig = FadeRig(tmp_path, params, auto_resume_after_own_failsafe=True)
    try:
        with rig.bridge, Service(rig.config, session=rig.pair.a) as svc:
            rig.sitl.start()
            assert rig.station.wait_heartbeat(timeout=10)
            vs = svc.core.vehicles[1]
            assert wait_until(lambda: (vs.failsafe.station, vs.failsafe.action) == (SERVICE_SYSTEM_ID, 2), 30), vs
            assert svc.core.counters["command.param_read"] == 2   # answered at once: SYSID_MYGCS, FS_ACTION
            _faded_until_lost(rig, svc)
            assert wait_until(lambda: rig.sitl.state().failsafe and rig.sitl.state().mode == HOLD, 10)
            station_command(rig.station, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, RTL)
            assert rig.sitl.state().mode == RTL
            rig.hop.restore()
            _paused_with(rig, svc, "RTL (11) is not what its FS_ACTION 2 enters: changed by a human")
            assert vs.failsafe.gcs_said is not None
    finally:
        rig.close()


def test_a_hold_of_the_rovers_failsafe_for_the_stations_link_says_so(tmp_path):
    """The station's link goes (MAVProxy closed, ``set heartbeat 0``) while the service drives:
    the rover says "GCS Failsafe" and holds (SYSID_MYGCS 255, FS_ACTION Hold). Paused by its
    operator, as any change the service did not make, but the reason says what the vehicle
    said just before: serve's line blamed a person's command that nobody gave. A station's
    own ``mode HOLD`` after the hand-back carries no such words."""
    params = (("FS_GCS_ENABLE", 1), ("SYSID_MYGCS", 255), ("FS_TIMEOUT", 1.5), ("FS_ACTION", 2))
    rig = FadeRig(tmp_path, params)
    beat = StationHeartbeat(rig.station)
    try:
        with rig.bridge, Service(rig.config, session=rig.pair.a) as svc:
            rig.sitl.start()
            assert rig.station.wait_heartbeat(timeout=10)   # (its link's address, for the station's heartbeat)
            assert wait_until(lambda: rig.sitl.rover.gcs_last_seen is not None, 10)
            vs = svc.core.vehicles[1]
            assert wait_until(lambda: vs.steps >= 2, 60), vs
            beat.beating.clear()
            assert wait_until(lambda: vs.control == "paused-by-operator", 10), (vs.control, rig.sitl.state())
            assert rig.sitl.state().failsafe and rig.sitl.state().mode == HOLD
            assert vs.control_reason == ('left GUIDED/armed (mode 4, armed True) without a command of the service: '
                                         'just before, it said "GCS Failsafe": its GCS failsafe\'s action, most '
                                         'likely (no heartbeat of its SYSID_MYGCS for FS_TIMEOUT s)'), vs.control_reason
            beat.beating.set()   # the station is back: "GCS Failsafe Cleared", the HOLD stays
            assert wait_until(lambda: not rig.sitl.state().failsafe, 10)
            reply = query_json(rig.pair.b, keys.service_queryable("robustloc", "mission"),
                               {"command": "resume", "vehicle": 1})
            assert reply["ok"] is not False, reply
            assert wait_until(lambda: vs.control == "service" and vs.link == "ready", 20), (vs.control, vs.link)
            station_command(rig.station, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
            assert wait_until(lambda: vs.control == "paused-by-operator", 10), vs.control
            assert "Failsafe" not in vs.control_reason, vs.control_reason
    finally:
        beat.close()
        rig.close()
