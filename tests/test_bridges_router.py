"""UdpRouter: Zenoh MAVLink keys <-> UDP/TCP, checked with MAVProxy and pymavlink clients."""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import free_port, wait_until
from pymavlink import mavutil

from robustloc.bridges import cli as bridges_cli
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.router import UdpRouter, check_endpoint
from robustloc.bridges.signing import SigningConfig, generate_key_file, load_key
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.errors import InputError

VENV_BIN = Path(sys.executable).parent
MAVPROXY = VENV_BIN / "mavproxy.py"


class HeartbeatVehicle:
    """A small pymavlink vehicle on Zenoh: 10 Hz heartbeat, records what it receives."""

    def __init__(self, session, signing=None):
        self.link = MavlinkLink(session, 1, side="vehicle", source_system=1, source_component=1, signing=signing)
        self.received = []
        self.link.add_callback(self.received.append)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self):
        while not self._stop.is_set():
            self.link.send(self.link.mav.heartbeat_encode(10, 3, 0, 15, 4))  # rover, ardupilot, GUIDED
            self._stop.wait(0.1)

    def got(self, msg_type, **fields):
        return next((m for m in list(self.received) if m.get_type() == msg_type
                     and all(getattr(m, k) == v for k, v in fields.items())), None)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.link.close()


def _tlog_heartbeat(tlog: Path, sysid: int):
    """First HEARTBEAT from ``sysid`` in a MAVProxy tlog, or None."""
    if not tlog.exists() or tlog.stat().st_size == 0:
        return None
    log = mavutil.mavlink_connection(str(tlog))
    try:
        return log.recv_match(type="HEARTBEAT", condition=f"HEARTBEAT.get_srcSystem()=={sysid}", blocking=False)
    finally:
        log.close()


@pytest.fixture
def mavlink2_env(monkeypatch):
    # pymavlink's mavutil picks its dialect module from MAVLINK20; keep it scoped to the test
    monkeypatch.setenv("MAVLINK20", "1")


def test_endpoint_validation(zenoh_session):
    assert check_endpoint("udpout:127.0.0.1:14550") == ("udpout", "127.0.0.1", 14550)
    for bad in ("udp://1.2.3.4:5", "serial:/dev/ttyS0:57600", "udpout:127.0.0.1", "tcp:host:99999", "udpin::5"):
        with pytest.raises(InputError):
            check_endpoint(bad)
    with pytest.raises(InputError):
        UdpRouter(zenoh_session, 1, "udpout:127.0.0.1:14550", endpoint_role="autopilot")


@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy not installed in the venv")
def test_mavproxy_sees_vehicle_heartbeat(zenoh_session, tmp_path):
    port = free_port("udp")
    tlog = tmp_path / "gcs.tlog"
    cmd = [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", "--daemon", "--non-interactive",
           "--nowait", "--default-modules=", f"--state-basedir={tmp_path}", f"--logfile={tlog}",
           "--cmd=set flushlogs 1"]  # write the tlog as it goes, so the test can read it while MAVProxy runs
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=tmp_path)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(ln.decode(errors="replace") for ln in proc.stdout),
                              daemon=True)
    reader.start()
    try:
        with HeartbeatVehicle(zenoh_session) as vehicle, \
                UdpRouter(zenoh_session, 1, f"udpout:127.0.0.1:{port}") as router:
            detected = wait_until(lambda: any("Detected vehicle 1:1" in ln for ln in lines), 20.0, 0.05)
            assert detected, "MAVProxy never reported the vehicle:\n" + "".join(lines)
            # MAVProxy's own heartbeat (system 255) came back through the router to the vehicle
            assert wait_until(lambda: any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 255
                                          for m in list(vehicle.received)), 10.0)
            # counted just after each frame is published (the vehicle may see it first)
            assert wait_until(lambda: router.stats["to_endpoint"] > 0 and router.stats["from_endpoint"] > 0, 5.0), \
                router.stats
            # MAVProxy's telemetry log holds the vehicle's heartbeats
            hb = wait_until(lambda: _tlog_heartbeat(tlog, 1), 10.0, 0.1)
            assert hb is not None and hb.type == 10 and hb.custom_mode == 15
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    assert proc.returncode is not None


def test_pymavlink_client_heartbeat_and_command(zenoh_session, mavlink2_env):
    port = free_port("udp")
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                        dialect="ardupilotmega")
    try:
        with HeartbeatVehicle(zenoh_session) as vehicle, \
                UdpRouter(zenoh_session, 1, f"udpout:127.0.0.1:{port}") as router:
            hb = client.wait_heartbeat(timeout=10)
            assert hb is not None and hb.get_srcSystem() == 1 and hb.type == 10
            client.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arm
            assert wait_until(lambda: vehicle.got("COMMAND_LONG", command=400), 5.0)
            # garbage from the ground station is counted and dropped, the router keeps going
            client.write(b"\x00not mavlink at all")
            bad = bytearray(client.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(client.mav))
            bad[-1] ^= 0xFF
            client.write(bytes(bad))
            client.mav.command_long_send(1, 1, 176, 0, 1, 15, 0, 0, 0, 0, 0)  # set mode GUIDED
            assert wait_until(lambda: vehicle.got("COMMAND_LONG", command=176), 5.0)
            assert wait_until(lambda: router.stats["garbage"] == 1 and router.stats["bad_crc"] == 1, 5.0), router.stats
    finally:
        client.close()


def test_signatures_survive_the_router(zenoh_session, tmp_path, mavlink2_env):
    key_file = generate_key_file(str(tmp_path / "k.key"))
    port = free_port("udp")
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, dialect="ardupilotmega")
    client.setup_signing(load_key(key_file), sign_outgoing=True, link_id=9)
    try:
        with HeartbeatVehicle(zenoh_session, signing=SigningConfig(key_file, link_id=1)) as vehicle, \
                UdpRouter(zenoh_session, 1, f"udpout:127.0.0.1:{port}"):
            hb = client.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
            assert hb is not None and hb._signed and hb._link_id == 1
            client.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            cmd = wait_until(lambda: vehicle.got("COMMAND_LONG", command=400), 5.0)
            assert cmd and cmd._signed and cmd._link_id == 9
    finally:
        client.close()


def test_tcp_endpoint_and_vehicle_role(zenoh_session, mavlink2_env):
    """Router connects by TCP to a 'vehicle' (pymavlink tcpin), GCS link on Zenoh commands it."""
    port = free_port("tcp")
    sitl = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=1, dialect="ardupilotmega")
    try:
        with MavlinkLink(zenoh_session, 1, side="gcs", source_system=255, source_component=190) as gcs, \
                UdpRouter(zenoh_session, 1, f"tcp:127.0.0.1:{port}", endpoint_role="vehicle"):
            deadline = time.monotonic() + 10
            hb = None
            while hb is None and time.monotonic() < deadline:
                sitl.mav.heartbeat_send(10, 3, 0, 15, 4)  # accepts the router's connection on first recv
                sitl.recv_msg()
                hb = gcs.recv_match("HEARTBEAT", timeout=0.2)
            assert hb is not None and hb.get_srcSystem() == 1
            gcs.send(gcs.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
            cmd = sitl.recv_match(type="COMMAND_LONG", blocking=True, timeout=5)
            assert cmd is not None and cmd.command == 400 and cmd.get_srcSystem() == 255
    finally:
        sitl.close()


def test_cli_bridge_udp(mavlink2_env, capsys):
    """``robustloc bridge udp`` over its own Zenoh session, stopped by an event."""
    zport, uport = free_port("tcp"), free_port("udp")
    parser = argparse.ArgumentParser()
    bridges_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bridge", "udp", "--vehicle", "1", "--endpoint", f"udpout:127.0.0.1:{uport}",
                              "--zenoh-listen", f"tcp/127.0.0.1:{zport}"])
    stop, ready = threading.Event(), threading.Event()
    result = {}
    runner = threading.Thread(target=lambda: result.setdefault("rc", args.func(args, stop, lambda r: ready.set())))
    runner.start()
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{uport}", source_system=255, dialect="ardupilotmega")
    try:
        assert ready.wait(10)
        with open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{zport}",))) as session, \
                HeartbeatVehicle(session):
            hb = client.wait_heartbeat(timeout=10)
            assert hb is not None and hb.get_srcSystem() == 1
    finally:
        stop.set()
        runner.join(10)
        client.close()
    assert result.get("rc") == 0
    printed = capsys.readouterr()
    assert json.loads(printed.out)["bridge"] == "udp"   # stdout: the counters' JSON line alone
    # stderr: what it bridges and where its session listens, as serve and sim say it
    assert printed.err == (f"robustloc bridge udp: vehicle 1 (robustloc/1/mavlink/out, robustloc/1/mavlink/in) <-> "
                           f"udpout:127.0.0.1:{uport} (a ground station there); zenoh peer, listen "
                           f"['tcp/127.0.0.1:{zport}'], connect []; Ctrl-C to stop\n"), printed.err


def test_cli_bridge_without_zenoh_endpoints_says_nothing_can_reach_it(capsys):
    """A bridge started with no Zenoh flag (a real session, scouting off) reaches nothing and
    is reached by nothing: its start line says so, as serve's and sim's do."""
    parser = argparse.ArgumentParser()
    bridges_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bridge", "udp", "--vehicle", "1", "--endpoint", f"udpin:127.0.0.1:{free_port('udp')}",
                              "--endpoint-role", "vehicle", "--duration", "0.1"])
    assert args.func(args) == 0
    printed = capsys.readouterr()
    assert "(a vehicle there); zenoh peer, listen [], connect [] - nothing outside this process can reach it: " \
           "give --zenoh-listen or --zenoh-connect" in printed.err, printed.err
    assert json.loads(printed.out)["to_endpoint"] == 0


def test_a_frame_split_over_two_datagrams_is_joined_and_a_truncated_one_loses_nothing_after_it(zenoh_session):
    """A vehicle behind a serial-to-UDP bridge (socat, a telemetry radio's UDP output) sends
    what it read, so a frame can end in the next datagram: ArduPilot's and pymavlink's
    parsers read UDP as a byte stream and take it. The router joins it when the next datagram
    completes a frame whose CRC holds; a datagram cut short that the next does not complete
    is one ``truncated``, and the whole frame after it goes through."""
    port = free_port("udp")
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    beat = lambda mode: bytes(mav.heartbeat_encode(10, 3, 0, mode, 4).pack(mav))  # noqa: E731
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with MavlinkLink(zenoh_session, 1, side="gcs", source_system=255, source_component=190) as gcs, \
                UdpRouter(zenoh_session, 1, f"udpin:127.0.0.1:{port}", endpoint_role="vehicle") as router:
            split = beat(15)
            for part in (split[:7], split[7:]):           # one frame over two datagrams
                vehicle.sendto(part, ("127.0.0.1", port))
            hb = gcs.recv_match("HEARTBEAT", timeout=5.0)
            assert hb is not None and hb.custom_mode == 15, router.stats
            time_frame = bytes(mav.system_time_encode(1, 2).pack(mav))
            vehicle.sendto(beat(4)[:9], ("127.0.0.1", port))   # cut short, never completed
            vehicle.sendto(time_frame + beat(0), ("127.0.0.1", port))
            assert gcs.recv_match("SYSTEM_TIME", timeout=5.0) is not None, router.stats
            hb = gcs.recv_match("HEARTBEAT", timeout=5.0)
            assert hb is not None and hb.custom_mode == 0, router.stats

            def counts() -> tuple[int, ...]:
                stats = router.stats
                return stats["from_endpoint"], stats["truncated"], stats["bad_crc"], stats["garbage"]

            # a frame is counted once its put returned: the station may have it first
            assert wait_until(lambda: counts() == (3, 1, 0, 0), 10), router.stats
    finally:
        vehicle.close()


def test_a_datagram_cut_short_and_followed_by_none_is_counted_truncated(zenoh_session):
    """The last datagram a vehicle sends before it goes quiet (a radio fading, a bridge
    stopped) ends in a frame cut short: the router keeps it for a next datagram that would
    complete it, but none comes, so once the endpoint is idle (HELD_IDLE_S, far longer than
    a serial bridge takes to send a frame's rest) it is one ``truncated``, not a count that
    never shows. The frame before it in that datagram went through at once."""
    port = free_port("udp")
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    beat = bytes(mav.heartbeat_encode(10, 3, 0, 15, 4).pack(mav))
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with MavlinkLink(zenoh_session, 1, side="gcs", source_system=255, source_component=190) as gcs, \
                UdpRouter(zenoh_session, 1, f"udpin:127.0.0.1:{port}", endpoint_role="vehicle") as router:
            vehicle.sendto(beat + beat[:9], ("127.0.0.1", port))
            assert gcs.recv_match("HEARTBEAT", timeout=5.0) is not None, router.stats
            assert wait_until(lambda: router.stats["truncated"] == 1, 10), router.stats
            stats = router.stats
            assert (stats["from_endpoint"], stats["bad_crc"], stats["garbage"]) == (1, 0, 0), stats
    finally:
        vehicle.close()
