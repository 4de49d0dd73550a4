"""MAVProxy (from PyPI, in the venv) drives the SITL rover over UDP, headless (issue 5)."""

from __future__ import annotations

import os
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from robustloc.sim.ardupilot import GUIDED
from robustloc.sim.params import default_params
from robustloc.sim.scenarios import PRESETS
from robustloc.sim.sitl import SitlConfig, SitlVehicle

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
