"""The precomputed frame packer against pymavlink's own pack: the same bytes, signed and
unsigned, and a signed target through a real link that a pymavlink receiver verifies."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from robustloc.bridges import autopilot
from robustloc.bridges.framing import FramePacker, frame_packers, new_mavlink
from robustloc.bridges.mavlink_link import FAST_PACKED, MavlinkLink
from robustloc.bridges.signing import SigningConfig, generate_key_file, load_key
from robustloc.errors import ConfigError

TYPES = ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "HEARTBEAT")


def _draw(rng: np.random.Generator, mav, name: str):
    """A message of ``name`` with random field values, about a third of them zero (the
    payload's trailing zeros are cut on the wire)."""
    def f():
        return 0.0 if rng.random() < 0.3 else float(rng.normal(0, 10.0 ** rng.integers(-3, 4)))

    def u(bits):
        return 0 if rng.random() < 0.3 else int(rng.integers(0, 2 ** bits))

    if name == "SET_POSITION_TARGET_LOCAL_NED":
        return mav.set_position_target_local_ned_encode(u(32), u(8), u(8), u(8), u(16), *(f() for _ in range(11)))
    if name == "COMMAND_LONG":
        return mav.command_long_encode(u(8), u(8), u(16), u(8), *(f() for _ in range(7)))
    return mav.heartbeat_encode(u(8), u(8), u(8), u(32), u(8))


def _signing(mav, key: bytes, link_id: int, timestamp: int) -> None:
    mav.signing.secret_key, mav.signing.sign_outgoing = key, True
    mav.signing.link_id, mav.signing.timestamp = link_id, timestamp


@pytest.mark.parametrize("name", TYPES)
@pytest.mark.parametrize("signed", [False, True])
def test_frames_are_pymavlinks_byte_for_byte(name, signed):
    rng = np.random.default_rng(sum(map(ord, name)) + signed)
    cls = M.mavlink_map[getattr(M, f"MAVLINK_MSG_ID_{name}")]
    packer = frame_packers(M, (name,))[cls]
    key = bytes(rng.integers(0, 256, 32, dtype=np.uint8))
    truncated = 0
    for _ in range(300):
        ids, seq = rng.integers(0, 256, 2), int(rng.integers(0, 256))
        ours, theirs = new_mavlink(int(ids[0]), int(ids[1])), new_mavlink(int(ids[0]), int(ids[1]))
        ours.seq = theirs.seq = seq
        if signed:
            link_id, stamp = int(rng.integers(0, 256)), int(rng.integers(0, 2 ** 48 - 1))
            _signing(ours, key, link_id, stamp)
            _signing(theirs, key, link_id, stamp)
        msg = _draw(rng, theirs, name)
        frame = packer.pack_message(msg, ours)
        assert frame == bytes(msg.pack(theirs))
        assert ours.seq == theirs.seq == seq   # neither advances the sequence number
        assert ours.signing.timestamp == theirs.signing.timestamp   # both advance it by one when signing
        truncated += len(frame) < 10 + cls.unpacker.size + 2 + (13 if signed else 0)
    # the trailing-zero cut was exercised (HEARTBEAT ends in mavlink_version, 3: see the next test)
    assert truncated > 0 or name == "HEARTBEAT"


def test_an_all_zero_payload_keeps_one_byte():
    mav = new_mavlink(1, 1)
    msg = mav.heartbeat_encode(0, 0, 0, 0, 0)
    msg.mavlink_version = 0
    packer = frame_packers(M, ("HEARTBEAT",))[M.MAVLink_heartbeat_message]
    frame = packer.pack_message(msg, mav)
    assert frame == bytes(msg.pack(mav)) and frame[1] == 1


def test_types_with_array_fields_have_no_packer():
    with pytest.raises(ConfigError, match="array fields"):
        FramePacker(M.MAVLink_statustext_message, M)
    assert frame_packers(M, ("NO_SUCH_MESSAGE",)) == {}


def test_a_signed_target_through_a_link_is_pymavlinks_frame_and_verifies(zenoh_pair, tmp_path):
    """The link packs the service's target with the precomputed packer: the frame is what
    pymavlink packs from the same codec state, and the vehicle's pymavlink parser (same key)
    accepts its signature and sequence numbers."""
    assert "SET_POSITION_TARGET_LOCAL_NED" in FAST_PACKED
    key_file = generate_key_file(str(tmp_path / "mavlink.key"))
    with MavlinkLink(zenoh_pair.a, 1, side="vehicle", source_system=1, source_component=1,
                     signing=SigningConfig(key_file, link_id=1)) as vehicle, \
            MavlinkLink(zenoh_pair.b, 1, side="gcs", source_system=255, source_component=190,
                        signing=SigningConfig(key_file, link_id=2)) as gcs:
        assert gcs.wait_for_peer(5.0) and vehicle.wait_for_peer(5.0)
        sent = []
        for k in range(5):
            msg = autopilot.encode(gcs.mav, 1, autopilot.GoTo(0.01 * k, 1.0 - 0.02 * k, 100 * k))
            seq = gcs.mav.seq
            frame = gcs.send(msg)
            ref = new_mavlink(255, 190)
            ref.seq = seq
            _signing(ref, load_key(key_file), 2, gcs.signing_timestamp - 1)
            assert frame == bytes(msg.pack(ref))
            sent.append(frame)
        got = [vehicle.recv_match("SET_POSITION_TARGET_LOCAL_NED", timeout=5.0) for _ in sent]
        assert all(m is not None and m._signed for m in got)
        assert [bytes(m.get_msgbuf()) for m in got] == sent
        assert [m.get_seq() for m in got] == [f[4] for f in sent]
        assert vehicle.stats["bad_signature"] == 0 and vehicle.stats["received"] == len(sent)


def test_the_targets_message_is_pymavlinks_attribute_for_attribute():
    """position_target copies the constant attributes instead of running pymavlink's
    constructor: the same message (type, every attribute, the header's), the same frame."""
    rng = np.random.default_rng(84)
    mav, ref = new_mavlink(255, 190), new_mavlink(255, 190)
    for _ in range(200):
        vehicle, stamp = int(rng.integers(1, 256)), int(rng.integers(-2 ** 33, 2 ** 33))
        x, y = (float(v) for v in rng.normal(0, 100, 2))
        ours = autopilot.position_target(vehicle, x, y, stamp)
        theirs = ref.set_position_target_local_ned_encode(stamp & 0xFFFFFFFF, vehicle, 1, M.MAV_FRAME_LOCAL_NED,
                                                          autopilot.POSITION_ONLY_MASK, x, y, 0.0,
                                                          0, 0, 0, 0, 0, 0, 0, 0)
        assert type(ours) is type(theirs) and ours.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
        mine, other = dict(vars(ours)), dict(vars(theirs))
        assert vars(mine.pop("_header")) == vars(other.pop("_header"))
        assert mine == other
        assert autopilot.encode(mav, vehicle, autopilot.GoTo(x, y, stamp)).to_dict() == theirs.to_dict()
        assert bytes(ours.pack(mav)) == bytes(theirs.pack(ref))
        mav.seq = ref.seq = (mav.seq + 1) % 256
