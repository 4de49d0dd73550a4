"""MAVProxy (from PyPI, in the venv) drives the SITL rover over UDP, headless."""

from __future__ import annotations

import math
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_until
from pymavlink import mavutil

from robustloc.sim.ardupilot import GUIDED
from robustloc.sim.params import default_params
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle
from robustloc.sim.telemetry import latlon, north_east

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Lines:
    """Every stdout line of a process, with waiting for a substring."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._pump, args=(stream,), daemon=True)
        self._thread.start()

    def _pump(self, stream) -> None:
        for line in iter(stream.readline, ""):
            self.lines.append(line.rstrip())
            self._q.put(line)

    def wait_for(self, text: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                if text in self._q.get(timeout=left):
                    return True
            except queue.Empty:
                break
        return False


@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_mavproxy_loads_params_changes_mode_and_arms(tmp_path):
    port = free_udp_port()
    n_params = len(default_params(PRESETS["paper-2016"], 1))
    tlog = tmp_path / "mav.tlog"
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(tmp_path))
    with SitlVehicle(PRESETS["paper-2016"], SitlConfig(seed=2, udp=(f"udpout:127.0.0.1:{port}",))) as sitl:
        proc = subprocess.Popen(
            [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", f"--logfile={tlog}",
             f"--state-basedir={tmp_path}", "--default-modules=param,mode,arm,cmdlong,log,misc,ftp"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
            cwd=tmp_path)
        out = Lines(proc.stdout)
        try:
            assert out.wait_for(f"Received {n_params} parameters", 25), "\n".join(out.lines[-30:])
            proc.stdin.write("mode GUIDED\n")
            proc.stdin.flush()
            assert out.wait_for("DO_SET_MODE: ACCEPTED", 10), "\n".join(out.lines[-30:])
            proc.stdin.write("arm throttle\n")
            proc.stdin.flush()
            assert out.wait_for("ARMED", 10), "\n".join(out.lines[-30:])
            proc.stdin.write("param show FS_TIMEOUT\n")
            proc.stdin.flush()
            assert out.wait_for("FS_TIMEOUT", 5)
            # MAVProxy writes its tlog from a thread: wait until the armed heartbeat is in it
            deadline = time.monotonic() + 10
            while not (tlog.exists() and tlog_heartbeats(tlog)) and time.monotonic() < deadline:
                time.sleep(0.1)  # poll with a deadline
            # MAVProxy's reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN): the rover comes back disarmed
            proc.stdin.write("reboot\n")
            proc.stdin.flush()
            assert out.wait_for("Rebooting", 10), "\n".join(out.lines[-30:])
            state = sitl.state()
            assert sitl.rover.reboots == 1 and not state.armed and state.mode != GUIDED
        finally:
            proc.stdin.close()  # EOF: MAVProxy stops
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
    # MAVProxy's own records: the parameter file, and the tlog shows GUIDED + armed
    parm = (tmp_path / "mav.parm").read_text().split("\n")
    assert sum(1 for line in parm if line.strip()) == n_params
    assert tlog_heartbeats(tlog), "tlog holds no armed GUIDED heartbeat"


def tlog_heartbeats(tlog: Path) -> list[tuple[int, int]]:
    """(custom_mode, base_mode) of the vehicle's armed GUIDED heartbeats in a tlog."""
    log = mavutil.mavlink_connection(str(tlog))
    found = []
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        if m.get_srcSystem() == 1 and m.custom_mode == GUIDED and m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
            found.append((m.custom_mode, m.base_mode))
    log.close()
    return found


@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_mavproxy_guided_lat_lon_drives_the_rover_and_the_map_matches_local(tmp_path):
    """MAVProxy's ``guided LAT LON ALT`` (DO_REPOSITION, degE7) drives the SITL rover there;
    ``wp list`` is answered; GLOBAL_POSITION_INT is LOCAL_POSITION_NED through the EKF origin."""
    port, watch = free_udp_port(), free_udp_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(tmp_path))
    goal = np.array([0.3, 0.2])   # m north, east of the origin: 4 s at the default 0.1 m/s
    lat, lon = latlon(goal)
    with SitlVehicle(PRESETS["paper-2016"], SitlConfig(seed=2, lockstep=False, udp=(
            f"udpout:127.0.0.1:{port}", f"udpout:127.0.0.1:{watch}"))) as sitl:
        seen = mavutil.mavlink_connection(f"udpin:127.0.0.1:{watch}", source_system=254, dialect="ardupilotmega")
        proc = subprocess.Popen(
            [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", f"--state-basedir={tmp_path}",
             "--default-modules=mode,arm,wp,cmdlong,misc"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
            cwd=tmp_path)
        out = Lines(proc.stdout)
        try:
            assert out.wait_for("Detected vehicle", 25), "\n".join(out.lines[-30:])
            for line, want in (("mode GUIDED", "DO_SET_MODE: ACCEPTED"), ("arm throttle", "ARMED"),
                               ("wp list", "Requesting 0 waypoints"),
                               (f"guided {lat:.7f} {lon:.7f} 0", "DO_REPOSITION: ACCEPTED")):
                proc.stdin.write(line + "\n")
                proc.stdin.flush()
                assert out.wait_for(want, 15), (line, "\n".join(out.lines[-30:]))
            asked = north_east(round(lat * 1e7) * 1e-7, round(lon * 1e7) * 1e-7)   # what degE7 carries
            assert wait_until(lambda: not sitl.state().moving and math.dist(sitl.state().believed[:2], asked) < 1e-6,
                              20), sitl.state()
            assert math.dist(asked, goal) < 0.02   # degE7: about 1 cm
            # the map position and the local one agree through the origin
            local = seen.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
            glob = seen.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
            assert local is not None and glob is not None
            assert math.dist(north_east(glob.lat * 1e-7, glob.lon * 1e-7), (local.x, local.y)) < 0.02
            assert seen.recv_match(type="GPS_RAW_INT", blocking=True, timeout=5) is not None
        finally:
            seen.close()
            proc.stdin.close()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
