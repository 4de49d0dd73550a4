"""More than one host, on loopback: two Zenoh routers (one ``robustloc router`` process on
127.0.0.2, the "vehicle host"; one router session in-process on 127.0.0.1, the "service
host", linked to the first), the SITL a client of the first, the service and an operator
clients of the second, all with the shipped ``zenoh-router.json5`` / ``zenoh-client.json5``
(addresses and ports substituted) and a fleet prefix. The mission completes through the
routers, the operator reads the estimate, and nothing is published outside the prefix."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import zenoh
from conftest import free_port, wait_until
from test_service import PAPER

from robustloc.bridges.messages import Estimate
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.cli import main
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.sitl import SitlConfig, SitlVehicle

EXAMPLES = Path(__file__).resolve().parents[1] / "service" / "examples"
FLEET = "fleet-a"
VEHICLE_HOST, SERVICE_HOST = "127.0.0.2", "127.0.0.1"


def example(name: str, out: Path, listen: str | None = None, connect: str | None = None) -> str:
    """The shipped example ``name`` with its placeholder locators replaced."""
    text = (EXAMPLES / name).read_text()
    if listen is not None:
        text = text.replace("tcp/0.0.0.0:7447", listen)
    if connect is not None:
        text = text.replace("tcp/10.0.0.1:7447", connect).replace("connect: { endpoints: [] }",
                                                                  f'connect: {{ endpoints: ["{connect}"] }}')
    path = out / f"{Path(name).stem}-{abs(hash((listen, connect)))}.json5"
    path.write_text(text)
    return str(path)


def start_router(config: str) -> tuple[subprocess.Popen, list[str], threading.Thread]:
    """``robustloc router --config FILE`` in a process of its own, once it is up: the
    process, its output lines (read as they come) and their reader."""
    proc = subprocess.Popen([sys.executable, "-m", "robustloc", "router", "--config", config],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ready = threading.Event()
    lines: list[str] = []

    def read():
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("robustloc router: zenoh"):
                ready.set()
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    if not ready.wait(60):
        proc.kill()
        raise AssertionError(f"router did not start: {lines}")
    return proc, lines, reader


def test_mission_through_two_routers_with_a_fleet_prefix(tmp_path, capsys):
    p1, p2 = free_port(), free_port()
    r1_locator, r2_locator = f"tcp/{VEHICLE_HOST}:{p1}", f"tcp/{SERVICE_HOST}:{p2}"
    r1, r1_output, r1_reader = start_router(example("zenoh-router.json5", tmp_path, listen=r1_locator))
    sessions: list[zenoh.Session] = []
    try:
        r2 = zenoh.open(zenoh.Config.from_file(
            example("zenoh-router.json5", tmp_path, listen=r2_locator, connect=r1_locator)))
        sessions.append(r2)
        assert wait_until(lambda: list(r2.info.routers_zid()), 20), "the two routers did not link"
        vehicle_conf = example("zenoh-client.json5", tmp_path, connect=r1_locator)
        service_conf = example("zenoh-client.json5", tmp_path, connect=r2_locator)
        vehicle = open_session(ZenohSettings(config_file=vehicle_conf))
        sessions.append(vehicle)
        operator = open_session(ZenohSettings(config_file=service_conf))
        sessions.append(operator)
        outside: list[str] = []
        inside: list[str] = []
        subs = [operator.declare_subscriber("**", lambda s: (inside if str(s.key_expr).startswith(f"{FLEET}/")
                                                             else outside).append(str(s.key_expr)))]
        config = ServiceConfig(prefix=FLEET, vehicles=(1,), max_steps=5, journal=str(tmp_path / "journal.db"),
                               zenoh_config=service_conf)
        sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=3, lockstep=True, prefix=FLEET), session=vehicle)
        with Service(config) as svc:   # its own session from the config: a client of the service host's router
            assert "client" in svc.zenoh_where and r2_locator in svc.zenoh_where
            with sim:
                assert svc.wait(timeout=60), "mission did not complete through the routers"
            state = svc.snapshot()
            assert sum(state["mission"]["steps"].values()) == 5 and state["mission"]["state"] == "completed"
            # the operator, on the service host's router, reads the estimate with the shipped client file
            assert main(["client", "--zenoh-config", service_conf, "--prefix", FLEET, "--timeout", "20",
                         "estimate"]) == 0
            est = Estimate.from_dict(json.loads(capsys.readouterr().out))
            assert est.step == state["estimate"]["step"] and list(est.source) == state["estimate"]["source"]
        for s in subs:
            s.undeclare()
        # everything the fleet published went under its prefix: telemetry, bearings, estimates, truth
        assert {f"{FLEET}/1/mavlink/out", f"{FLEET}/1/bearing", f"{FLEET}/estimate", f"{FLEET}/sim/truth"} <= \
            set(inside), sorted(set(inside))
        assert outside == [], sorted(set(outside))
    finally:
        for s in reversed(sessions):
            s.close()
        os.kill(r1.pid, signal.SIGTERM)
        r1.wait(20)
        r1_reader.join(10)
    assert r1.returncode == 0 and "robustloc router: stopped\n" in r1_output   # SIGTERM: a clean stop
