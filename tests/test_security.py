"""Security, MAVLink 2 signing between the service and the SITL.

The service and the SITL rover share one 0600 key made by the test. A five-step mission runs
signed end to end; then a rogue Zenoh session connected to the SITL's session injects
SET_POSITION_TARGET_LOCAL_NED and COMMAND_LONG frames on ``robustloc/1/mavlink/in``:
unsigned, signed with another key, and replayed (signed frames of the service captured
on the wire during the mission, played again later). The SITL rejects and counts every one
(link stats), and never acts on any of them: no COMMAND_ACK, no new leg, position, mode,
arming and speed unchanged. Signed frames from a holder of the key still work. The key
file must be 0600 (``robustloc serve`` / ``robustloc sim`` exit 1 with one line) and the key
(bytes or hex) appears in no log record, error message or tlog.
"""

from __future__ import annotations

import logging
import os
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import open_zenoh_pair, wait_until, zenoh_config
from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink, new_mavlink
from robustloc.bridges.signing import SigningConfig, generate_key_file, load_key
from robustloc.errors import SecurityError
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.sim.ardupilot import GUIDED, POSITION_ONLY_MASK
from robustloc.sim.scenarios import load_scenario
from robustloc.sim.sitl import SitlConfig, SitlVehicle

PAPER = load_scenario("paper-2016")
ROGUE_SYSID, ROGUE_COMPID = 250, 190
QUIET = 1.0  # s: bounded wait for something that must not happen


def _secret_forms(key: bytes) -> list[bytes]:
    return [key, key.hex().encode(), key.hex().upper().encode(), repr(key).encode()]


def _target(mav, x: float, y: float):
    return mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
                                                     x, y, 0.0, 0, 0, 0, 0, 0, 0, 0, 0)


def _change_speed(mav, speed: float):
    return mav.command_long_encode(1, 1, M.MAV_CMD_DO_CHANGE_SPEED, 0, 1, speed, -1, 0, 0, 0, 0)


def _disarm(mav):
    return mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)


class Wire:
    """A sniffer on the SITL's session: every frame on ``mavlink/in`` and ``/out``, time-stamped
    (written as a tlog at the end), and the COMMAND_ACKs the rover sends, decoded."""

    def __init__(self, session: zenoh.Session) -> None:
        self.frames: list[tuple[float, str, bytes]] = []
        self.acks: list = []
        self._decoder = new_mavlink(0, 0)   # no key: pymavlink decodes signed frames without checking
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber(keys.mavlink_in("robustloc", 1), lambda s: self._on(s, "in")),
                      session.declare_subscriber(keys.mavlink_out("robustloc", 1), lambda s: self._on(s, "out"))]

    def _on(self, sample, direction: str) -> None:
        frame = sample.payload.to_bytes()
        with self._lock:
            self.frames.append((time.time(), direction, frame))
            if direction == "out":
                try:
                    msg = self._decoder.decode(bytearray(frame))
                except Exception:  # noqa: BLE001 - not our concern here
                    return
                if msg.get_type() == "COMMAND_ACK":
                    self.acks.append(msg)

    def sent_in(self, msg_type: str) -> list[bytes]:
        """Frames the service sent to the vehicle, of one message type (decoded without the key)."""
        out = []
        with self._lock:
            frames = [f for _t, d, f in self.frames if d == "in"]
        for f in frames:
            msg = new_mavlink(0, 0).decode(bytearray(f))
            if msg.get_type() == msg_type:
                out.append(f)
        return out

    def acks_to(self, sysid: int) -> list:
        with self._lock:
            return [a for a in self.acks if a.target_system == sysid]

    def write_tlog(self, path: Path) -> None:
        with self._lock, open(path, "wb") as fh:   # tlog: big-endian uint64 us, then the raw frame
            for t, _d, frame in self.frames:
                fh.write(struct.pack(">Q", int(t * 1e6)) + frame)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _snapshot(sim: SitlVehicle):
    st = sim.state()
    return {"mode": st.mode, "armed": st.armed, "legs": st.legs_completed, "true": st.true,
            "moving": st.moving, "speed_override": sim.rover.speed_override}


def test_signed_mission_rejects_unsigned_wrong_key_and_replayed_commands(tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    key_file = generate_key_file(str(tmp_path / "mavlink.key"))
    other_key = generate_key_file(str(tmp_path / "other.key"))
    key = load_key(key_file)
    assert oct(os.stat(key_file).st_mode & 0o777) == "0o600"

    pair = open_zenoh_pair()          # a: the SITL's session (listens), b: the service's
    rogue = zenoh.open(zenoh_config(connect=(pair.endpoint,)))
    wire = Wire(pair.a)
    sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=3, lockstep=True), session=pair.a,
                      signing=SigningConfig(key_file, timestamp_file=str(tmp_path / "sitl.ts")))
    # on_complete "none": the rover stays GUIDED and armed after the mission, for the replays below
    config = ServiceConfig(vehicles=(1,), max_steps=5, journal=str(tmp_path / "journal.db"), signing_key=key_file,
                           on_complete="none")
    links: list[MavlinkLink] = []
    try:
        assert wait_until(lambda: len(list(pair.a.info.peers_zid())) == 2, 10), "rogue did not connect"
        with Service(config, session=pair.b) as svc:
            sim.start()
            assert svc.wait(timeout=60), "signed mission did not complete"
            state = svc.core.state()
            assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: 5}
            svc_stats = svc.links[1].stats
            sitl_stats = sim.link_stats
            # signed both ways, nothing refused during the mission
            assert svc_stats["received"] > 10 and sitl_stats["received"] >= 5
            for s in (svc_stats, sitl_stats):
                assert s["bad_signature"] == 0 and s["unsigned_rejected"] == 0, s
            captured_targets = wire.sent_in("SET_POSITION_TARGET_LOCAL_NED")
            captured_commands = wire.sent_in("COMMAND_LONG")
            assert len(captured_targets) >= 5 and captured_commands
            assert all(f[2] & 0x01 for _t, _d, f in wire.frames), "a frame went out unsigned"
            assert wait_until(lambda: not sim.state().moving, 10)
            before = _snapshot(sim)
            assert before["mode"] == GUIDED and before["armed"] and before["speed_override"] is None
            acks_before = len(wire.acks)

            plain = MavlinkLink(rogue, 1, side="gcs", source_system=ROGUE_SYSID, source_component=ROGUE_COMPID)
            forged = MavlinkLink(rogue, 1, side="gcs", source_system=ROGUE_SYSID, source_component=ROGUE_COMPID,
                                 signing=SigningConfig(other_key, link_id=7, timestamp_file=str(tmp_path / "o.ts")))
            links += [plain, forged]
            assert plain.wait_for_peer(5) and forged.wait_for_peer(5)
            far = (before["true"][0] + 3.0, before["true"][1] - 3.0)

            def attack(link, frames_or_msgs, counter, expected):
                for item in frames_or_msgs:
                    if isinstance(item, bytes):
                        link.send_raw(item)
                    else:
                        link.send(item)
                assert wait_until(lambda: sim.link_stats[counter] >= expected, 5), (counter, sim.link_stats)
                time.sleep(QUIET)  # bounded: the rover must do nothing in this window
                assert sim.link_stats[counter] == expected, sim.link_stats
                assert _snapshot(sim) == before
                assert len(wire.acks) == acks_before, [a.to_dict() for a in wire.acks[acks_before:]]

            # 1. unsigned: refused as unsigned
            attack(plain, [_target(plain.mav, *far), _change_speed(plain.mav, 99.0), _disarm(plain.mav)],
                   "unsigned_rejected", 3)
            # 2. signed with another key: bad signature
            attack(forged, [_target(forged.mav, *far), _change_speed(forged.mav, 99.0), _disarm(forged.mav)],
                   "bad_signature", 3)
            # 3. replay: the service's own first target and first command, captured on the wire;
            #    the stream (link 0, 255/191) has signed newer frames since, so their timestamps are old
            attack(plain, [captured_targets[0], captured_commands[0]], "bad_signature", 5)
            assert sim.link_stats["unsigned_rejected"] == 3

            # 4. a holder of the key (another link id = another signing stream) is obeyed
            good = MavlinkLink(rogue, 1, side="gcs", source_system=ROGUE_SYSID, source_component=ROGUE_COMPID,
                               signing=SigningConfig(key_file, link_id=3, timestamp_file=str(tmp_path / "g.ts")))
            links.append(good)
            assert good.wait_for_peer(5)
            good.send(_change_speed(good.mav, 0.5))
            ack = wait_until(lambda: wire.acks_to(ROGUE_SYSID), 5)
            assert ack and ack[0].command == M.MAV_CMD_DO_CHANGE_SPEED and ack[0].result == M.MAV_RESULT_ACCEPTED
            assert sim.rover.speed_override == 0.5
            near = sim.state().believed[:2]
            good.send(_target(good.mav, near[0] + 0.02, near[1]))
            assert wait_until(lambda: sim.state().legs_completed == before["legs"] + 1, 10)
            assert sim.link_stats["bad_signature"] == 5 and sim.link_stats["unsigned_rejected"] == 3
            final_stats = sim.link_stats
        sim.stop()
    finally:
        for link in links:
            link.close()
        wire.close()
        rogue.close()
        pair.b.close()
        pair.a.close()
    assert final_stats["received"] > sitl_stats["received"]

    # the key never leaks: not in any log record, nor in a tlog of the whole exchange
    tlog = tmp_path / "wire.tlog"
    wire.write_tlog(tlog)
    data = tlog.read_bytes()
    for form in _secret_forms(key):
        assert form not in data
        assert form.decode("latin-1") not in caplog.text
    assert any("signing on" in r.getMessage() for r in caplog.records)  # the logs did talk about signing
    mlog = mavutil.mavlink_connection(str(tlog))
    n = 0
    while mlog.recv_match(blocking=False) is not None:
        n += 1
    assert n > 20  # the tlog is a real one: pymavlink reads it back


def test_key_file_mode_0644_refused_with_one_line(tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    key_file = generate_key_file(str(tmp_path / "mavlink.key"))
    key = load_key(key_file)
    os.chmod(key_file, 0o644)
    with pytest.raises(SecurityError) as err:
        load_key(key_file)
    assert "0644" in str(err.value) and "chmod 600" in str(err.value)
    # the service refuses to start
    with zenoh.open(zenoh_config()) as session, pytest.raises(SecurityError, match="0644"):
        Service(ServiceConfig(journal=str(tmp_path / "svc.db"), signing_key=key_file), session=session).start()
    assert not (tmp_path / "svc.db").exists()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    journal = tmp_path / "never.db"
    serve = subprocess.run([sys.executable, "-m", "robustloc.cli", "serve", "--signing-key", key_file,
                            "--journal", str(journal)], capture_output=True, text=True, timeout=60, env=env)
    sim = subprocess.run([sys.executable, "-m", "robustloc.cli", "sim", "--signing-key", key_file, "--duration", "5"],
                         capture_output=True, text=True, timeout=60, env=env)
    for proc in (serve, sim):
        assert proc.returncode == 1, (proc.stdout, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "0644" in lines[0] and "signing key" in lines[0], proc.stderr
    assert not journal.exists(), "the service wrote its journal before refusing the key"
    texts = [str(err.value), serve.stderr, serve.stdout, sim.stderr, sim.stdout, caplog.text]
    for form in _secret_forms(key):
        for text in texts:
            assert form.decode("latin-1") not in text


def test_the_sitl_signs_its_udp_link_too_an_unsigned_gcs_gets_no_effect(tmp_path):
    """``--signing-key`` applies to every link of the SITL: over UDP (no Zenoh at all) an
    unsigned pymavlink ground station's GUIDED and arm change nothing; a signed one is obeyed."""
    from conftest import free_port
    from robustloc.bridges.signing import clock_timestamp

    key_file = generate_key_file(str(tmp_path / "mavlink.key"))
    port = free_port("udp")
    sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=3, udp=(f"udpout:127.0.0.1:{port}",)),
                      signing=SigningConfig(key_file, timestamp_file=str(tmp_path / "sitl.ts")))

    def gcs(signed: bool):
        c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                       dialect="ardupilotmega")
        if signed:
            c.setup_signing(load_key(key_file), sign_outgoing=True, initial_timestamp=clock_timestamp())
        return c

    with sim:
        unsigned = gcs(False)
        try:
            assert unsigned.wait_heartbeat(timeout=5) is not None   # it hears the rover (signed frames parse)
            for _ in range(3):
                unsigned.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               GUIDED, 0, 0, 0, 0, 0)
                unsigned.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:   # no effect at all, for 2 s
                assert sim.state().mode != GUIDED and not sim.state().armed
                time.sleep(0.05)
        finally:
            unsigned.close()
        signed = gcs(True)
        try:
            assert signed.wait_heartbeat(timeout=5) is not None
            signed.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                         GUIDED, 0, 0, 0, 0, 0)
            assert wait_until(lambda: sim.state().mode == GUIDED, 5)
            signed.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            assert wait_until(lambda: sim.state().armed, 5)
        finally:
            signed.close()


def test_bearing_hmac_refuses_unsigned_and_forged_bearings(tmp_path):
    """``bearing_key`` on the service and the SITL (one key per vehicle, ``{vehicle}`` in the
    path): the signed mission completes; a rogue Zenoh peer's bearings on the vehicle's key
    are refused and counted when unsigned, signed with another key, or a captured signed
    bearing with its azimuth changed. The captured one played back unchanged passes the
    check and is a duplicate (the MAC proves who wrote it, the (vehicle, seq, time) check
    that it is not new)."""
    from robustloc.bridges.signing import PayloadKeys, payload_mac

    template = str(tmp_path / "bearing-{vehicle}.key")
    generate_key_file(template.replace("{vehicle}", "1"))
    other = load_key(generate_key_file(str(tmp_path / "other.key")))
    pair = open_zenoh_pair()          # a: the service's session (listens), b: the SITL's
    rogue = zenoh.open(zenoh_config(connect=(pair.endpoint,)))
    captured: list[tuple[bytes, bytes | None]] = []   # what an eavesdropper on the service's link sees
    sub = pair.a.declare_subscriber(keys.bearing("robustloc", 1), lambda s: captured.append(
        (s.payload.to_bytes(), None if s.attachment is None else s.attachment.to_bytes())))
    sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=3, lockstep=True, bearing_key=template), session=pair.b)
    config = ServiceConfig(vehicles=(1,), max_steps=6, journal=str(tmp_path / "journal.db"), bearing_key=template)
    try:
        assert wait_until(lambda: len(list(pair.a.info.peers_zid())) == 2, 10), "rogue did not connect"
        with Service(config, session=pair.a) as svc:
            sim.start()
            assert wait_until(lambda: len(captured) >= 2, 30), "no bearing seen on the wire"
            payload, mac = captured[0]
            assert mac == PayloadKeys(template, (1,)).sign(1, payload)   # the SITL signs what it publishes
            changed = payload.replace(b'"azimuth":', b'"azimuth":0.5,"x":', 1)
            pub = rogue.declare_publisher(keys.bearing("robustloc", 1))
            pub.put(payload)                                              # unsigned
            pub.put(payload, attachment=payload_mac(other, payload))      # another key
            pub.put(changed, attachment=mac)                              # altered after signing
            pub.put(payload, attachment=b"hmac-sha256:" + b"0" * 64)      # forged
            pub.put(payload, attachment=mac)                              # a replay: valid, already journaled

            def counters():
                return {k: n for k, n in svc.core.diagnostics().counters.items() if k.startswith(("bearing.", "rej"))}

            assert wait_until(lambda: counters().get("bearing.bad_signature", 0) == 3, 10), counters()
            assert wait_until(lambda: counters().get("bearing.already_journaled", 0) >= 1, 10), counters()
            assert counters().get("bearing.unsigned", 0) == 1
            assert svc.wait(timeout=60), "signed mission did not complete"
            state = svc.core.state()
            assert state["mission"]["state"] == "completed" and state["mission"]["steps"] == {1: 6}
            c = counters()
            assert c["rejected.bearing"] == 4 and c["bearing.accepted"] == len(svc.core.est.bearings)
        sim.stop()
    finally:
        sub.undeclare()
        rogue.close()
        pair.b.close()
        pair.a.close()


def test_camera_bearings_signed_by_the_vision_bridge_reach_a_service_that_requires_them(tmp_path):
    """The camera path under ``bearing_key``: the SITL renders frames (no goniometer), the
    vision bridge signs each bearing it publishes, and the service, which refuses unsigned
    bearings, completes the mission on them; every bearing it accepted came from the camera."""
    from robustloc.bridges.signing import PayloadKeys
    from robustloc.bridges.vision import VisionBridge

    key = generate_key_file(str(tmp_path / "bearing.key"))
    pair = open_zenoh_pair()
    sim = SitlVehicle(PAPER, SitlConfig(vehicle=1, seed=5, lockstep=True, camera=True, goniometer=False),
                      session=pair.b)
    config = ServiceConfig(vehicles=(1,), max_steps=5, journal=str(tmp_path / "journal.db"), bearing_key=key)
    try:
        with VisionBridge(pair.b, 1, bearing_keys=PayloadKeys(key, (1,))) as bridge, \
                Service(config, session=pair.a) as svc:
            sim.start()
            assert svc.wait(timeout=90), ("mission did not complete", svc.core.diagnostics().counters)
            counters = svc.core.diagnostics().counters
            assert counters.get("bearing.unsigned", 0) == 0 and counters.get("bearing.bad_signature", 0) == 0
            assert counters["bearing.accepted"] >= 5 and bridge.counters["bearings"] >= counters["bearing.accepted"]
        sim.stop()
    finally:
        pair.b.close()
        pair.a.close()
