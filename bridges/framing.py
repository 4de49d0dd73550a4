"""Split bytes into raw MAVLink frames and classify bad ones, without re-encoding.

A Zenoh sample carries one raw frame (several back-to-back frames are accepted too);
a UDP datagram or a TCP stream may carry several or partial frames. The splitter
reads the MAVLink 1/2 header to find each frame's length, so the bytes forwarded are
exactly the bytes received (CRC and signature intact).
"""

from __future__ import annotations

import hashlib
import importlib
import operator
import struct
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from robustloc.errors import ConfigError

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_V1 = 6
HEADER_V2 = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
MAX_FRAME = HEADER_V2 + 255 + CRC_LEN + SIGNATURE_LEN

# reasons a chunk of bytes is not a usable frame (stats counter names)
GARBAGE = "garbage"
TRUNCATED = "truncated"
BAD_CRC = "bad_crc"
BAD_SIGNATURE = "bad_signature"
UNSIGNED_REJECTED = "unsigned_rejected"
UNKNOWN_ID = "unknown_id"


def load_dialect(name: str) -> ModuleType:
    """The pymavlink MAVLink 2 dialect module ``pymavlink.dialects.v20.<name>``."""
    if not name.isidentifier():
        raise ConfigError(f"MAVLink dialect name {name!r} is not valid")
    try:
        return importlib.import_module(f"pymavlink.dialects.v20.{name}")
    except ModuleNotFoundError as exc:
        raise ConfigError(f"unknown MAVLink dialect {name!r} (pymavlink.dialects.v20.{name})") from exc


def new_mavlink(source_system: int, source_component: int, dialect: str | ModuleType = "ardupilotmega") -> Any:
    """A pymavlink ``MAVLink`` codec object (MAVLink 2) with the given ids.

    Use it to build messages: ``mav.heartbeat_encode(...)``; pack with ``msg.pack(mav)``.
    """
    module = load_dialect(dialect) if isinstance(dialect, str) else dialect
    for name, value in (("source_system", source_system), ("source_component", source_component)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255:
            raise ConfigError(f"{name} must be an integer 0..255, got {value!r}")
    mav = module.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
    mav.robust_parsing = True
    return mav


_HEADER_V2 = struct.Struct("<BBBBBBBHB")   # magic, len, incompat, compat, seq, sys, comp, msgid lo16, hi8
_CRC = struct.Struct("<H")
_SIGN_HEAD = struct.Struct("<BQ")             # link id, timestamp (its low 6 bytes go on the wire)


class FramePacker:
    """The MAVLink 2 frame of one message type from its field values, byte for byte what
    pymavlink's ``msg.pack(mav)`` gives (the payload's trailing zeros cut, the CRC with the
    type's crc_extra, the signature when ``mav.signing.sign_outgoing``, whose timestamp it
    then advances by one as pymavlink does), without the header and buffer objects
    pymavlink builds on every call. Like ``msg.pack`` it leaves ``mav.seq`` as it is;
    unlike it, the message object is not changed (no ``get_msgbuf()`` afterwards).
    For message types without array fields (:func:`frame_packers`)."""

    __slots__ = ("_crc", "_extra", "_fields", "_payload", "msgid")

    def __init__(self, message_class: type, dialect: ModuleType) -> None:
        if any(message_class.array_lengths):
            raise ConfigError(f"{message_class.msgname} has array fields: no precomputed packer")
        self.msgid = message_class.id
        self._payload = message_class.unpacker
        self._fields = operator.attrgetter(*message_class.ordered_fieldnames)
        self._extra = bytes((message_class.crc_extra,))
        self._crc = dialect.x25crc   # pymavlink's own CRC (fastcrc's C one when installed)

    def pack_message(self, msg: Any, mav: Any) -> bytes:
        """The frame of ``msg`` (an instance of this packer's type) with ``mav``'s ids."""
        return self.pack(mav, self._fields(msg))

    def pack(self, mav: Any, values: tuple) -> bytes:
        """The frame of the field values ``values``, in the type's wire order."""
        payload = self._payload.pack(*values).rstrip(b"\0") or b"\0"
        signing = mav.signing
        signed = signing.sign_outgoing
        msgid = self.msgid
        frame = _HEADER_V2.pack(MAGIC_V2, len(payload), IFLAG_SIGNED if signed else 0, 0, mav.seq, mav.srcSystem,
                                mav.srcComponent, msgid & 0xFFFF, msgid >> 16) + payload
        frame += _CRC.pack(self._crc(frame[1:] + self._extra).crc)
        if not signed:
            return frame
        frame += _SIGN_HEAD.pack(signing.link_id, signing.timestamp)[:7]
        frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
        signing.timestamp += 1
        return frame


def frame_packers(dialect: ModuleType, names: tuple[str, ...]) -> dict[type, FramePacker]:
    """{message class: its :class:`FramePacker`} for the message ``names`` (such as
    ``"SET_POSITION_TARGET_LOCAL_NED"``) that ``dialect`` has."""
    classes = (dialect.mavlink_map.get(getattr(dialect, f"MAVLINK_MSG_ID_{name}", None)) for name in names)
    return {cls: FramePacker(cls, dialect) for cls in classes if cls is not None}


def frame_length(buf: bytes | bytearray | memoryview, offset: int = 0) -> int | None:
    """Total length of the frame starting at ``buf[offset]`` (a magic byte), or None if
    the header is not complete yet."""
    magic = buf[offset]
    avail = len(buf) - offset
    if magic == MAGIC_V2:
        if avail < 3:
            return None
        plen, iflags = buf[offset + 1], buf[offset + 2]
        return HEADER_V2 + plen + CRC_LEN + (SIGNATURE_LEN if iflags & IFLAG_SIGNED else 0)
    if avail < 2:
        return None
    return HEADER_V1 + buf[offset + 1] + CRC_LEN


def frame_msgid(buf: bytes | bytearray | memoryview) -> int | None:
    """The message id in the header of the frame ``buf`` starts with (MAVLink 2 or 1),
    read without decoding or checking it; None if ``buf`` starts with no complete header."""
    if len(buf) >= HEADER_V2 and buf[0] == MAGIC_V2:
        return buf[7] | buf[8] << 8 | buf[9] << 16
    if len(buf) >= HEADER_V1 and buf[0] == MAGIC_V1:
        return buf[5]
    return None


def frame_source(buf: bytes | bytearray | memoryview) -> tuple[int, int] | None:
    """The (system, component) in the header of the frame ``buf`` starts with (MAVLink 2 or
    1), read without decoding or checking it (as :func:`frame_msgid`); None if ``buf``
    starts with no complete header."""
    if len(buf) >= HEADER_V2 and buf[0] == MAGIC_V2:
        return buf[5], buf[6]
    if len(buf) >= HEADER_V1 and buf[0] == MAGIC_V1:
        return buf[3], buf[4]
    return None


@dataclass(frozen=True)
class Chunk:
    """One piece of input: a complete frame (``error`` None) or rejected bytes."""

    data: bytes
    error: str | None = None


def split_frames(buf: bytes | bytearray | memoryview, final: bool = True) -> tuple[list[Chunk], int]:
    """Split ``buf`` into frames.

    Returns (chunks, consumed). Bytes before a magic byte become one GARBAGE chunk. With
    ``final`` (a datagram / sample), an incomplete frame at the end is a TRUNCATED chunk;
    without it (a stream), it is left unconsumed for the next call.
    Frames with unknown incompat flags are GARBAGE.
    """
    chunks: list[Chunk] = []
    i, n = 0, len(buf)
    while i < n:
        if buf[i] not in (MAGIC_V1, MAGIC_V2):
            j = i + 1
            while j < n and buf[j] not in (MAGIC_V1, MAGIC_V2):
                j += 1
            chunks.append(Chunk(bytes(buf[i:j]), GARBAGE))
            i = j
            continue
        length = frame_length(buf, i)
        if length is None or i + length > n:
            if final:
                chunks.append(Chunk(bytes(buf[i:n]), TRUNCATED))
                i = n
            break
        frame = bytes(buf[i:i + length])
        if frame[0] == MAGIC_V2 and frame[2] & ~IFLAG_SIGNED:
            chunks.append(Chunk(frame, GARBAGE))
        else:
            chunks.append(Chunk(frame))
        i += length
    return chunks, i


def split_datagram(held: bytes, data: bytes, mav: Any, dialect: ModuleType) -> tuple[list[Chunk], bytes]:
    """Split one UDP datagram ``data`` into frames, as :func:`split_frames`, joined to the
    incomplete frame ``held`` that ended the datagram before it (b"": none). A sender behind
    a serial-to-UDP bridge sends what it read, so a frame may end in the next datagram; the
    autopilot's and pymavlink's parsers read UDP as a stream and take it. ``held`` joins
    ``data`` when that makes a first frame which ``mav`` decodes (its CRC holds: a known
    message id); otherwise it is one TRUNCATED chunk and ``data`` is split alone, so a frame
    that starts the datagram is never lost to a head cut short. Returns (chunks, the new
    held: an incomplete frame at the end of ``data``, kept for the next datagram)."""
    if held:
        joined, used = split_frames(held + data, final=False)
        if joined and joined[0].error is None and len(joined[0].data) > len(held) \
                and decode_frame(mav, dialect, joined[0].data)[1] is None:
            return joined, (held + data)[used:]
    chunks, used = split_frames(data, final=False)
    head = [Chunk(held, TRUNCATED)] if held else []
    return head + chunks, data[used:]


def classify_decode_error(frame: bytes, message: str) -> str:
    """Counter name for a pymavlink ``MAVError`` raised while decoding ``frame``."""
    text = message.lower()
    if "crc" in text:
        return BAD_CRC
    if "signature" in text:
        signed = frame[0] == MAGIC_V2 and bool(frame[2] & IFLAG_SIGNED)
        return BAD_SIGNATURE if signed else UNSIGNED_REJECTED
    if "length" in text or "unpack" in text:
        return TRUNCATED
    return GARBAGE


def decode_frame(mav: Any, dialect: ModuleType, frame: bytes) -> tuple[Any | None, str | None]:
    """Decode one complete frame with ``mav`` (checks CRC and, if set up, signature).

    Returns (message, None) or (None, reason). Unknown message ids return
    (MAVLink_unknown, UNKNOWN_ID) so a router can still forward them.
    """
    try:
        msg = mav.decode(bytearray(frame))
    except dialect.MAVError as exc:
        return None, classify_decode_error(frame, str(exc.message))
    except (struct.error, IndexError, ValueError, TypeError) as exc:  # pymavlink is not always tidy
        return None, classify_decode_error(frame, str(exc))
    if isinstance(msg, dialect.MAVLink_unknown):
        return msg, UNKNOWN_ID
    if isinstance(msg, dialect.MAVLink_bad_data):
        return None, GARBAGE
    return msg, None
