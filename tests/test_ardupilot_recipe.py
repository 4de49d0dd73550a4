"""docs/ardupilot.md, command by command, with ``robustloc sim`` standing in for ArduPilot:
the vehicle with two UDP outputs, MAVProxy alongside on the first, the UDP bridge on the
second, the service with the field-100m mission model, the example bearing publisher with a
beacon, then a stop: the vehicle holds."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from conftest import free_port, listening_ports, query_json, wait_until, zenoh_config
from robustloc.bridges import keys
from test_sim_mavproxy import MAVPROXY, Lines

ROOT = Path(__file__).resolve().parents[1]
ROBUSTLOC = [sys.executable, "-m", "robustloc.cli"]


@pytest.mark.slow
@pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed in this environment")
def test_the_ardupilot_recipe_runs_as_written(tmp_path):
    gcs_port, bridge_port, zport, zbridge = free_port("udp"), free_port("udp"), free_port(), free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(tmp_path))
    procs: list[subprocess.Popen] = []

    def run(cmd: list[str], **kw) -> subprocess.Popen:
        p = subprocess.Popen(cmd, cwd=tmp_path, env=env, **kw)
        procs.append(p)
        return p

    try:
        # 1. the vehicle, two outputs; MAVProxy on the first
        run(ROBUSTLOC + ["sim", "--scenario", "field-100m", "--realtime", "--no-zenoh", "--udp", f"udpout:127.0.0.1:{gcs_port}",
                         "--udp", f"udpout:127.0.0.1:{bridge_port}"], stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        gcs = run([sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{gcs_port}", f"--state-basedir={tmp_path}",
                   "--default-modules=mode,arm,cmdlong,misc"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                  stderr=subprocess.STDOUT, text=True)
        out = Lines(gcs.stdout)
        assert out.wait_for("Detected vehicle", 30), "\n".join(out.lines[-20:])
        # 2. the service (listening) and the bridge
        serve = Lines(run(ROBUSTLOC + ["serve", "--scenario", "field-100m", "--vehicle", "1", "--journal", "field.db",
                                       "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--max-steps", "400"],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True).stdout)   # its log: a failure's lines
        # the bridge once the service runs, as a person types it after the service's line: the
        # sensor below, started before the service, would have bearings of before the service
        # heard the vehicle, which its publisher's cache hands the service and nothing places
        assert serve.wait_for("robustloc serve: prefix robustloc", 60), serve.lines
        run(ROBUSTLOC + ["bridge", "udp", "--endpoint", f"udpin:127.0.0.1:{bridge_port}", "--endpoint-role", "vehicle",
                         "--vehicle", "1", "--zenoh-listen", f"tcp/127.0.0.1:{zbridge}",
                         "--zenoh-connect", f"tcp/127.0.0.1:{zport}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # 3. bearings: the example publisher (it listens nowhere; its bearings through the
        # project's bearing publisher) with a beacon at the field's source, connected to the
        # service (its bearings) and the bridge (the vehicle's position), started once the
        # bridge listens, as a person types it after the bridge's line
        assert wait_until(lambda: zbridge in listening_ports(), 60), "the bridge does not listen"
        run([sys.executable, str(ROOT / "examples" / "bearing_publisher.py"), "--connect", f"tcp/127.0.0.1:{zport}",
             "--connect", f"tcp/127.0.0.1:{zbridge}", "--vehicle", "1", "--beacon", "100,40"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # 4. watch, and stop
        with zenoh.open(zenoh_config(connect=(f"tcp/127.0.0.1:{zport}",))) as s:
            mission = keys.service_queryable("robustloc", "mission")

            def steps() -> int:
                try:
                    return sum(query_json(s, mission)["mission"]["steps"].values())
                except (AssertionError, KeyError):
                    return 0

            assert wait_until(lambda: steps() >= 5, 60), "\n".join(out.lines[-20:] + ["-- serve:"] + serve.lines[-30:])
            assert query_json(s, mission, {"command": "stop"})["ok"]
            assert out.wait_for("HOLD", 15), "\n".join(out.lines[-20:])   # on_complete, seen by the GCS
            state = query_json(s, keys.service_queryable("robustloc", "state"))
            assert state["mission"]["state"] == "stopped"
            # every step completed on a bearing of its own (the first look at arming is one more
            # only when the sensor connected before it: the docs start the sensor last)
            done = sum(state["mission"]["steps"].values())
            assert done >= 5 and state["counters"].get("rejected.bearing", 0) == 0
            assert state["estimate"]["bearings"] >= done, (state["estimate"], state["mission"])
    finally:
        if gcs.stdin and not gcs.stdin.closed:
            gcs.stdin.close()
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
