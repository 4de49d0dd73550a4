"""MAVLink 2 signing on MavlinkLink: key files, policy, replay, timestamp persistence, no key in logs."""

from __future__ import annotations

import logging
import os
import threading

import pytest
from conftest import wait_until

from robustloc.bridges import keys
from robustloc.bridges.framing import new_mavlink
from robustloc.bridges.mavlink_link import MavlinkLink
from robustloc.bridges.signing import (
    SigningConfig, clock_timestamp, generate_key_file, key_from_passphrase, load_key, read_saved_timestamp,
    write_key_file,
)
from robustloc.errors import ConfigError, SecurityError


@pytest.fixture
def key_file(tmp_path):
    return generate_key_file(str(tmp_path / "mavlink.key"))


def _link(session, side, key_file=None, allow=(), sysid=None):
    signing = None if key_file is None else SigningConfig(key_file, link_id=1 if side == "vehicle" else 2,
                                                          allow_unsigned=frozenset(allow))
    return MavlinkLink(session, 1, side=side, source_system=sysid or (1 if side == "vehicle" else 255),
                       source_component=1, signing=signing)


def _heartbeat(link):
    return link.mav.heartbeat_encode(10, 3, 0, 15, 4)


def _command(link):
    return link.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)


def _wait_counter(link, name, value, timeout=5.0):
    return wait_until(lambda: link.stats[name] >= value, timeout)


def test_key_file_must_be_0600(tmp_path, key_file):
    assert oct(os.stat(key_file).st_mode & 0o777) == "0o600"
    assert len(load_key(key_file)) == 32
    os.chmod(key_file, 0o644)
    with pytest.raises(SecurityError, match="0644"):
        load_key(key_file)
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(os.urandom(32).hex() + "\n")
    os.chmod(hexfile, 0o600)
    assert len(load_key(str(hexfile))) == 32
    short = tmp_path / "short.key"
    short.write_bytes(b"0123")
    os.chmod(short, 0o600)
    with pytest.raises(SecurityError, match="32 raw bytes"):
        load_key(str(short))
    with pytest.raises(SecurityError, match="does not exist"):
        load_key(str(tmp_path / "missing.key"))


def test_world_readable_key_refused_by_link(zenoh_session, key_file):
    os.chmod(key_file, 0o640)
    with pytest.raises(SecurityError):
        _link(zenoh_session, "vehicle", key_file)


def test_unknown_allow_unsigned_name(zenoh_session, key_file):
    with pytest.raises(ConfigError, match="NOT_A_MESSAGE"):
        _link(zenoh_session, "vehicle", key_file, allow=("NOT_A_MESSAGE",))


def test_signed_frames_accepted(zenoh_pair, key_file):
    with _link(zenoh_pair.a, "vehicle", key_file) as vehicle, _link(zenoh_pair.b, "gcs", key_file) as gcs:
        assert gcs.wait_for_peer(5.0) and vehicle.wait_for_peer(5.0)
        frame = gcs.send(_command(gcs))
        assert frame[2] & 0x01  # incompat flag: signed
        assert len(frame) == 10 + frame[1] + 2 + 13
        cmd = vehicle.recv_match("COMMAND_LONG", timeout=5.0)
        assert cmd is not None and cmd._signed and cmd.command == 400
        vehicle.send(_heartbeat(vehicle))
        hb = gcs.recv_match("HEARTBEAT", timeout=5.0)
        assert hb is not None and hb._signed


def test_unsigned_rejected_unless_allowed(zenoh_pair, key_file):
    with _link(zenoh_pair.a, "vehicle", key_file, allow=("HEARTBEAT",)) as vehicle, \
            _link(zenoh_pair.b, "gcs") as plain_gcs:
        assert plain_gcs.wait_for_peer(5.0)
        plain_gcs.send(_command(plain_gcs))      # command path: refused
        plain_gcs.send(_heartbeat(plain_gcs))    # named in allow_unsigned: admitted
        hb = vehicle.recv_match(timeout=5.0)
        assert hb is not None and hb.get_type() == "HEARTBEAT" and not hb._signed
        assert vehicle.stats["unsigned_rejected"] == 1
        assert vehicle.stats["received"] == 1


def test_wrong_key_rejected(zenoh_pair, key_file, tmp_path):
    other_key = generate_key_file(str(tmp_path / "other.key"))
    with _link(zenoh_pair.a, "vehicle", key_file) as vehicle, _link(zenoh_pair.b, "gcs", other_key) as gcs:
        assert gcs.wait_for_peer(5.0)
        gcs.send(_command(gcs))
        assert _wait_counter(vehicle, "bad_signature", 1)
        assert vehicle.stats["received"] == 0
        assert vehicle.recv(timeout=0.05) is None


def test_replayed_frame_rejected(zenoh_pair, key_file):
    with _link(zenoh_pair.a, "vehicle", key_file) as vehicle, _link(zenoh_pair.b, "gcs", key_file) as gcs:
        assert gcs.wait_for_peer(5.0)
        old = gcs.send(_command(gcs))
        assert vehicle.recv_match("COMMAND_LONG", timeout=5.0) is not None
        gcs.send(_heartbeat(gcs))
        assert vehicle.recv_match("HEARTBEAT", timeout=5.0) is not None
        gcs.send_raw(old)  # a recorded frame played again: its timestamp is not newer
        assert _wait_counter(vehicle, "bad_signature", 1)
        assert vehicle.stats["received"] == 2


def test_timestamp_persisted_and_never_goes_back(zenoh_session, key_file):
    ts_file = key_file + ".timestamp"
    future = clock_timestamp() + 10**9  # about 2.8 hours ahead of the clock
    with open(ts_file, "w") as fh:
        fh.write(f"{future}\n")
    link = _link(zenoh_session, "vehicle", key_file)
    assert link.signing_timestamp > future  # max(clock, saved) on start
    frame = link.send(_heartbeat(link))
    sent_ts = int.from_bytes(frame[-12:-6], "little")
    assert sent_ts > future
    link.close()
    assert read_saved_timestamp(ts_file) >= sent_ts
    assert oct(os.stat(ts_file).st_mode & 0o777) == "0o600"


def test_timestamp_persisted_periodically(zenoh_session, key_file):
    ts_file = key_file + ".timestamp"
    cfg = SigningConfig(key_file, link_id=3, persist_interval=0.05)
    with MavlinkLink(zenoh_session, 1, side="vehicle", source_system=1, source_component=1, signing=cfg) as link:
        before = read_saved_timestamp(ts_file)
        for _ in range(3):
            link.send(_heartbeat(link))
        sent = link.signing_timestamp
        # the worker saves at least every persist_interval even with no traffic
        assert wait_until(lambda: read_saved_timestamp(ts_file) >= sent, 5.0)
        assert sent > before


def test_key_never_logged(zenoh_pair, key_file, caplog, tmp_path):
    key = load_key(key_file)
    caplog.set_level(logging.DEBUG)
    other = generate_key_file(str(tmp_path / "other.key"))
    with _link(zenoh_pair.a, "vehicle", key_file) as vehicle, _link(zenoh_pair.b, "gcs", key_file) as gcs, \
            _link(zenoh_pair.b, "gcs", other, sysid=254) as intruder:
        assert gcs.wait_for_peer(5.0)
        gcs.send(_command(gcs))
        intruder.send(_command(intruder))
        assert vehicle.recv_match("COMMAND_LONG", timeout=5.0) is not None
        assert _wait_counter(vehicle, "bad_signature", 1)
        text = caplog.text + repr(vehicle) + repr(vehicle.mav.signing.secret_key) + str(vehicle.stats)
    assert "signing on" in caplog.text  # the logs did cover the signing set-up
    for form in (key.hex(), key.hex().upper(), repr(key), str(key)):
        assert form not in text
    with pytest.raises(SecurityError) as info:
        os.chmod(key_file, 0o666)
        load_key(key_file)
    assert key.hex() not in str(info.value) and repr(key) not in str(info.value)


def test_signing_is_threadsafe_under_concurrent_send(zenoh_pair, key_file):
    with _link(zenoh_pair.a, "vehicle", key_file) as vehicle, _link(zenoh_pair.b, "gcs", key_file) as gcs:
        assert gcs.wait_for_peer(5.0)
        n = 50
        threads = [threading.Thread(target=lambda: [gcs.send(_heartbeat(gcs)) for _ in range(n)]) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert wait_until(lambda: vehicle.stats["received"] + vehicle.stats["bad_signature"] >= 2 * n, 10.0)
        assert vehicle.stats["received"] == 2 * n and vehicle.stats["bad_signature"] == 0


def test_passphrase_key_matches_mavproxy(tmp_path):
    import hashlib
    path = write_key_file(str(tmp_path / "pp.key"), key_from_passphrase("correct horse"))
    assert load_key(path) == hashlib.sha256(b"correct horse").digest()
    with pytest.raises(SecurityError, match="already exists"):
        write_key_file(path, key_from_passphrase("x"))


def test_a_forged_far_future_frame_does_not_lock_the_genuine_stream_out(zenoh_pair, key_file, tmp_path):
    """One frame of the genuine stream's ids, signed with another key and stamped years ahead:
    refused, and the genuine frames after it still pass (pymavlink alone kept its timestamp)."""
    with _link(zenoh_pair.a, "vehicle", key_file) as vehicle, _link(zenoh_pair.b, "gcs", key_file) as gcs:
        assert gcs.wait_for_peer(5.0) and vehicle.wait_for_peer(5.0)
        gcs.send(_heartbeat(gcs))
        assert vehicle.recv_match("HEARTBEAT", timeout=5.0) is not None
        rogue = new_mavlink(255, 1)   # the ground station's system and component, its link id
        rogue.signing.secret_key = load_key(generate_key_file(str(tmp_path / "rogue.key")))
        rogue.signing.link_id, rogue.signing.sign_outgoing = 2, True
        rogue.signing.timestamp = clock_timestamp() + 10**13   # about three years ahead
        forged = bytes(_command(gcs).pack(rogue))
        zenoh_pair.b.put(keys.mavlink_in(keys.DEFAULT_PREFIX, 1), forged)
        assert _wait_counter(vehicle, "bad_signature", 1)
        for _ in range(3):
            gcs.send(_command(gcs))
            assert vehicle.recv_match("COMMAND_LONG", timeout=5.0) is not None
        assert vehicle.stats["bad_signature"] == 1


def test_peer_callbacks_hear_other_stations_only_when_their_frames_verify(zenoh_pair, key_file, tmp_path):
    """The service's side hears another ground station's commands on the vehicle's key only
    if they are signed with the vehicle's key (those the vehicle obeys); its own are skipped."""
    heard = []
    with _link(zenoh_pair.a, "gcs", key_file) as service:
        service.add_peer_callback(lambda msg: heard.append((msg.get_srcSystem(), msg.get_type())))
        with _link(zenoh_pair.b, "gcs", key_file, sysid=250) as station, \
                _link(zenoh_pair.b, "gcs", sysid=251) as plain, \
                _link(zenoh_pair.b, "gcs", generate_key_file(str(tmp_path / "other.key")), sysid=252) as rogue:
            assert station.wait_for_peer(5.0)
            service.send(_command(service))   # its own: skipped
            for link in (plain, rogue, station):
                link.send(_command(link))
            assert wait_until(lambda: heard, 5.0)
            assert not wait_until(lambda: len(heard) > 1, 1.0)
            assert heard == [(250, "COMMAND_LONG")]
