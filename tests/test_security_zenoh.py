"""Security, Zenoh side: TLS with mutual authentication, and access control.

Certificates come from a throw-away CA the test makes with the ``openssl`` CLI (the venv
has no ``cryptography``). The configs are the shipped examples
``service/examples/zenoh-tls-{router,peer}.json5`` and ``zenoh-acl.json5`` with their
placeholder paths and port substituted, so the examples themselves are what is tested.

- TLS: SITL on the listening (router) session, service connecting as a peer, a 5-step
  mission completes over ``tls/127.0.0.1:<port>``; peers with a certificate of another CA,
  with no certificate, without the CA, or over plain tcp never join (no peer or router in
  their session info, nothing received, their frames never reach the SITL).
- ACL: same, with ``zenoh-acl.json5`` on the SITL's node and MAVLink signing off (so only
  the ACL stands between a rogue and the rover): the service's targets drive the mission;
  an admitted observer reads telemetry but its targets and commands never reach the SITL;
  a stranger with a valid certificate but an unlisted name gets nothing at all.
- ACL on the service: only the operator's config and mission requests reach the service
  and only the sensor's bearings do; the observer, a stranger and the other identities
  get no reply and change nothing (the config, the mission, the bearings the service saw).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import free_port, query_json, wait_until
from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink, new_mavlink
from robustloc.bridges.messages import Bearing
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.service.config import SERVICE_SYSTEM_ID, ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.ardupilot import POSITION_ONLY_MASK
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")

EXAMPLES = Path(__file__).resolve().parents[1] / "service" / "examples"
PLACEHOLDER_DIR = "/etc/robustloc/tls"
PAPER = load_scenario("paper-2016")
ROGUE_SYSID = 250
QUIET = 1.5  # s: bounded wait for something that must not happen


# ---------------------------------------------------------------- certificates (openssl CLI)

def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)


def make_ca(d: Path, name: str) -> None:
    """``<name>.pem`` / ``<name>-key.pem``: a self-signed EC P-256 CA."""
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(d / f"{name}-key.pem"), "-out", str(d / f"{name}.pem"), "-days", "2",
             "-subj", f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")


def make_cert(d: Path, ca: str, cn: str, file: str | None = None) -> None:
    """``<file>.pem`` / ``<file>-key.pem`` signed by CA ``ca``: CN ``cn``, SAN 127.0.0.1 and localhost."""
    file = file or cn
    ext = d / f"{file}.ext"
    ext.write_text("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                   "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n")
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(d / f"{file}-key.pem"), "-out", str(d / f"{file}.csr"), "-subj", f"/CN={cn}")
    _openssl("x509", "-req", "-in", str(d / f"{file}.csr"), "-CA", str(d / f"{ca}.pem"),
             "-CAkey", str(d / f"{ca}-key.pem"), "-CAcreateserial", "-out", str(d / f"{file}.pem"),
             "-days", "2", "-extfile", str(ext))
    (d / f"{file}-key.pem").chmod(0o600)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    make_ca(d, "ca")
    make_ca(d, "other-ca")
    make_cert(d, "ca", "robustloc-router", "router")
    make_cert(d, "ca", "robustloc-service", "service")
    make_cert(d, "ca", "robustloc-observer", "observer")
    make_cert(d, "ca", "robustloc-operator", "operator")
    make_cert(d, "ca", "robustloc-sensor", "sensor")
    make_cert(d, "ca", "stranger")
    make_cert(d, "other-ca", "robustloc-service", "impostor")   # the service's name, another CA
    return d


def example(name: str, out: Path, pki: Path, port: int, identity: str = "service") -> str:
    """The example config ``name`` with placeholders replaced; returns the written path."""
    text = (EXAMPLES / name).read_text()
    assert PLACEHOLDER_DIR in text and ":7447" in text
    text = text.replace(f"{PLACEHOLDER_DIR}/service", f"{PLACEHOLDER_DIR}/{identity}")
    text = text.replace(PLACEHOLDER_DIR, str(pki)).replace(":7447", f":{port}").replace("0.0.0.0", "127.0.0.1")
    path = out / f"{identity}-{name}"
    path.write_text(text)
    return str(path)


def rogue_config(port: int, pki: Path, cert: str | None, ca: bool = True, scheme: str = "tls",
                 mode: str = "peer") -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"{scheme}/127.0.0.1:{port}"]))
    tls = {"enable_mtls": True}
    if ca:
        tls["root_ca_certificate"] = str(pki / "ca.pem")
    if cert:
        tls.update(connect_certificate=str(pki / f"{cert}.pem"), connect_private_key=str(pki / f"{cert}-key.pem"))
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def joined(session: zenoh.Session) -> bool:
    return bool(list(session.info.peers_zid()) or list(session.info.routers_zid()))


class Inbox:
    """Every frame on ``robustloc/1/mavlink/in`` as the SITL's own session sees it (after the ACL)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.sources: list[int] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.mavlink_in("robustloc", 1), self._on)

    def _on(self, sample) -> None:
        msg = new_mavlink(0, 0).decode(bytearray(sample.payload.to_bytes()))
        with self._lock:
            self.sources.append(msg.get_srcSystem())

    def count(self, sysid: int) -> int:
        with self._lock:
            return self.sources.count(sysid)

    def close(self) -> None:
        self._sub.undeclare()


class Listener:
    """Counts samples a (rogue) session receives on ``robustloc/**`` from elsewhere (its own
    puts on ``mavlink/in`` reach it locally and are not counted)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.n = 0
        self._sub = session.declare_subscriber("robustloc/**", self._on)

    def _on(self, sample) -> None:
        if not str(sample.key_expr).endswith("/mavlink/in"):
            self.n += 1


def _target(mav, x: float, y: float):
    return mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
                                                     x, y, 0.0, 0, 0, 0, 0, 0, 0, 0, 0)


def _change_speed(mav, speed: float):
    return mav.command_long_encode(1, 1, M.MAV_CMD_DO_CHANGE_SPEED, 0, 1, speed, -1, 0, 0, 0, 0)


def keep_sending(links, msg_fn, window: float, until=None) -> bool:
    """Send ``msg_fn(link)`` on every link each 0.1 s for ``window`` s (a late route still gets
    its chance); stop early and return True once ``until()`` holds."""
    deadline = time.monotonic() + window
    while time.monotonic() < deadline:
        for link in links:
            link.send(msg_fn(link))
        if until is not None and until():
            return True
        time.sleep(0.1)
    return until is not None and bool(until())


def _open_listening(config_file: str) -> zenoh.Session:
    return open_session(ZenohSettings(config_file=config_file))


def _run_mission(tmp_path: Path, sim_session: zenoh.Session, service_conf: str, steps: int = 5):
    sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=5, lockstep=True), session=sim_session)
    # on_complete "none": the rover stays GUIDED with its last destination, where it takes the
    # DO_CHANGE_SPEED the tests send (Rover refuses one in HOLD: Mode::set_desired_speed)
    config = ServiceConfig(vehicles=(1,), max_steps=steps, journal=str(tmp_path / "journal.db"),
                           zenoh_config=service_conf, on_complete="none")
    svc = Service(config).start()   # opens its own session from the example config
    sim.start()
    return svc, sim


def test_mission_over_mtls_and_peers_without_the_ca_cannot_join(tmp_path, pki):
    port = free_port()
    router_conf = example("zenoh-tls-router.json5", tmp_path, pki, port)
    peer_conf = example("zenoh-tls-peer.json5", tmp_path, pki, port)
    sim_session = _open_listening(router_conf)
    inbox = Inbox(sim_session)
    rogues: list[zenoh.Session] = []
    links: list[MavlinkLink] = []
    svc = sim = None
    try:
        svc, sim = _run_mission(tmp_path, sim_session, peer_conf)
        assert wait_until(lambda: joined(svc.session), 10), "service did not join over TLS"
        assert svc.wait(timeout=60), "mission over TLS did not complete"
        state = svc.core.state()
        assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: 5}
        assert inbox.count(SERVICE_SYSTEM_ID) >= 5

        # peers that must not get in: another CA (even with the service's name), no
        # certificate (mTLS), no CA (the router's certificate is not trusted), plain tcp
        bad = {"impostor": rogue_config(port, pki, "impostor"), "no-cert": rogue_config(port, pki, None),
               "no-ca": rogue_config(port, pki, "service", ca=False),
               "tcp": rogue_config(port, pki, "service", scheme="tcp")}
        listeners = {}
        for name, conf in bad.items():
            s = zenoh.open(conf)
            rogues.append(s)
            listeners[name] = Listener(s)
            link = MavlinkLink(s, 1, side="gcs", source_system=ROGUE_SYSID, source_component=190)
            links.append(link)
            link.send(_change_speed(link.mav, 42.0))
        # an admitted peer proves the negative window is long enough: it joins and is heard
        ok = zenoh.open(rogue_config(port, pki, "observer"))
        rogues.append(ok)
        ok_listener = Listener(ok)
        assert wait_until(lambda: joined(ok) and ok_listener.n > 0, 10), "a peer with a valid certificate is refused"
        time.sleep(QUIET)   # bounded: a refused peer must stay out during this window
        for name, s in zip(bad, rogues):
            assert not joined(s), f"{name} peer joined"
            assert listeners[name].n == 0, f"{name} peer received {listeners[name].n} samples"
        keep_sending(links, lambda link: _change_speed(link.mav, 42.0), QUIET)
        assert inbox.count(ROGUE_SYSID) == 0
        assert sim.rover.speed_override is None

        # TLS authenticates but does not authorise: an admitted peer's unsigned command is
        # obeyed (this is what zenoh-acl.json5 and MAVLink signing are for)
        ok_link = MavlinkLink(ok, 1, side="gcs", source_system=ROGUE_SYSID, source_component=190)
        links.append(ok_link)
        assert ok_link.wait_for_peer(5)
        assert keep_sending([ok_link], lambda link: _change_speed(link.mav, 0.75), 5,
                            until=lambda: sim.rover.speed_override == 0.75)
        # the inbox is another subscriber of the SITL's session: its callback may come just after the rover's
        assert wait_until(lambda: inbox.count(ROGUE_SYSID) >= 1, 5)
    finally:
        for link in links:
            link.close()
        if svc is not None:
            svc.stop()
        if sim is not None:
            sim.stop()
        inbox.close()
        for s in rogues:
            s.close()
        sim_session.close()


def test_acl_lets_only_the_service_command_the_vehicle(tmp_path, pki):
    port = free_port()
    acl_conf = example("zenoh-acl.json5", tmp_path, pki, port)
    peer_conf = example("zenoh-tls-peer.json5", tmp_path, pki, port)
    sim_session = _open_listening(acl_conf)
    inbox = Inbox(sim_session)
    sessions: list[zenoh.Session] = []
    links: list[MavlinkLink] = []
    svc = sim = None
    try:
        svc, sim = _run_mission(tmp_path, sim_session, peer_conf)
        observer = zenoh.open(rogue_config(port, pki, "observer"))
        stranger = zenoh.open(rogue_config(port, pki, "stranger"))
        sessions += [observer, stranger]
        obs_link = MavlinkLink(observer, 1, side="gcs", source_system=ROGUE_SYSID, source_component=190)
        str_link = MavlinkLink(stranger, 1, side="gcs", source_system=ROGUE_SYSID + 1, source_component=190)
        links += [obs_link, str_link]
        # the service's targets get through: the mission completes
        assert svc.wait(timeout=60), "mission under ACL did not complete"
        state = svc.core.state()
        assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: 5}
        assert inbox.count(SERVICE_SYSTEM_ID) >= 5
        assert sim.link_stats["received"] >= 5
        # both rogues are connected over mTLS (valid certificates of the CA) ...
        assert wait_until(lambda: joined(observer) and joined(stranger), 10)
        # ... the observer may read telemetry, the stranger gets nothing
        assert obs_link.recv_match("HEARTBEAT", timeout=5) is not None, "observer cannot read telemetry"
        assert wait_until(lambda: not sim.state().moving, 10)
        before = sim.state()
        # bounded: for QUIET s the rogues keep sending targets and commands; none may arrive
        far = (before.true[0] + 3.0, before.true[1] - 3.0)
        keep_sending([obs_link, str_link], lambda link: _target(link.mav, *far), QUIET / 2)
        keep_sending([obs_link, str_link], lambda link: _change_speed(link.mav, 99.0), QUIET / 2)
        assert inbox.count(ROGUE_SYSID) == 0 and inbox.count(ROGUE_SYSID + 1) == 0
        after = sim.state()
        assert (after.legs_completed, after.true, after.mode, after.armed) == \
            (before.legs_completed, before.true, before.mode, before.armed)
        assert sim.rover.speed_override is None
        assert obs_link.recv_match("COMMAND_ACK", timeout=0.1,
                                   condition=lambda m: m.target_system == ROGUE_SYSID) is None
        assert str_link.recv(timeout=0.1) is None and str_link.stats["received"] == 0
        # the same command from the service's identity is delivered and obeyed: from the running
        # service, and from a peer that has just joined with the service's certificate
        svc.links[1].send(_change_speed(svc.links[1].mav, 0.5))
        assert wait_until(lambda: sim.rover.speed_override == 0.5, 5)
        twin = zenoh.open(rogue_config(port, pki, "service"))
        sessions.append(twin)
        twin_link = MavlinkLink(twin, 1, side="gcs", source_system=ROGUE_SYSID + 2, source_component=190)
        links.append(twin_link)
        assert keep_sending([twin_link], lambda link: _change_speed(link.mav, 0.75), 5,
                            until=lambda: sim.rover.speed_override == 0.75)
        assert inbox.count(ROGUE_SYSID + 2) >= 1
    finally:
        for link in links:
            link.close()
        if svc is not None:
            svc.stop()
        if sim is not None:
            sim.stop()
        inbox.close()
        for s in sessions:
            s.close()
        sim_session.close()


def _answers(session: zenoh.Session, name: str, request: dict | None, window: float) -> list:
    """Replies to a request on ``robustloc/service/<name>``, tried for up to ``window`` s
    (a route may come up late) until one comes."""
    key = keys.service_queryable("robustloc", name)
    payload = {} if request is None else {"payload": json.dumps(request).encode()}
    deadline = time.monotonic() + window
    while True:
        replies = [json.loads(r.ok.payload.to_bytes()) for r in session.get(key, timeout=0.5, **payload) if r.ok]
        if replies or time.monotonic() > deadline:
            return replies


def test_acl_lets_only_the_operator_change_the_service_and_the_sensor_publish_bearings(tmp_path, pki):
    port = free_port()
    acl_conf = example("zenoh-acl.json5", tmp_path, pki, port)
    peer_conf = example("zenoh-tls-peer.json5", tmp_path, pki, port)
    sim_session = _open_listening(acl_conf)
    sessions: dict[str, zenoh.Session] = {}
    svc = sim = None
    try:
        svc, sim = _run_mission(tmp_path, sim_session, peer_conf, steps=8)
        for name in ("observer", "operator", "sensor", "stranger"):
            # clients of the listening node: it routes their traffic to and from the service
            # (peers would only reach the node's own session)
            sessions[name] = zenoh.open(rogue_config(port, pki, name, mode="client"))
        assert wait_until(lambda: joined(svc.session) and all(joined(s) for s in sessions.values()), 10)
        # the observer may read the service's state: its queries do get through
        assert _answers(sessions["observer"], "state", None, 10), "the observer cannot read the service's state"
        candidates = svc.core.config.candidates

        def bearing_rejections() -> int:
            return svc.core.diagnostics().counters.get("rejected.bearing", 0)

        def put_bearing(session: zenoh.Session, vehicle: int) -> None:
            # a well-formed bearing of a vehicle the service does not drive: if it arrives,
            # the service counts it (rejected.bearing, "unknown vehicle N")
            session.put(keys.bearing("robustloc", vehicle),
                        Bearing(vehicle=vehicle, time=1.0, azimuth=0.5, frame="world", sigma=0.1).to_bytes())

        # everyone but the operator: config and mission writes get no reply and change nothing;
        # everyone but the sensor: bearings never reach the service
        before = bearing_rejections()
        for name in ("observer", "sensor", "stranger"):
            assert _answers(sessions[name], "config", {"candidates": 91}, QUIET / 3) == [], name
            assert _answers(sessions[name], "mission", {"command": "stop"}, 0.1) == [], name
        for name in ("observer", "operator", "stranger"):
            put_bearing(sessions[name], 7)
        time.sleep(QUIET / 3)   # bounded: a refused bearing must not arrive in this window
        assert svc.core.config.candidates == candidates and svc.core.counters["config.changes"] == 0
        assert svc.core.mission != "stopped"
        assert bearing_rejections() == before
        assert not any("unknown vehicle 7" in r.reason for r in svc.core.rejections)
        # the same from the identities allowed to: the sensor's bearing arrives (and is counted
        # as of an unknown vehicle), the operator's change is applied
        assert wait_until(lambda: put_bearing(sessions["sensor"], 8) or bearing_rejections() > before, 5, 0.1)
        assert any("unknown vehicle 8" in r.reason for r in svc.core.rejections)
        reply = _answers(sessions["operator"], "config", {"candidates": 100}, 10)
        assert reply and reply[0]["ok"] is True and svc.core.config.candidates == 100
        assert svc.wait(timeout=60), "mission under ACL did not complete"
        assert query_json(svc.session, keys.service_queryable("robustloc", "state"))["config"]["candidates"] == 100
    finally:
        if svc is not None:
            svc.stop()
        if sim is not None:
            sim.stop()
        for s in sessions.values():
            s.close()
        sim_session.close()
