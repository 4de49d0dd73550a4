"""MAVLink 2 message signing for one link (MAVLink signing guide; pymavlink ``setup_signing``).

The secret is a 32-byte key in a file that only its owner may read (mode 0600 or
0400; anything readable or writable by group/others raises :class:`SecurityError`).
The file holds either the 32 raw bytes or 64 hex digits. The signing timestamp
(units of 10 us since 2015-01-01 00:00 UTC) is persisted beside the key in
``<key>.timestamp``: at least every ``persist_interval`` seconds and on close; on start
the link uses ``max(clock, saved)`` so it never reuses a timestamp after a restart or a
clock jump backwards.

The same key file conventions serve the optional HMAC on bearing messages
(:class:`PayloadKeys`), for deployments without Zenoh access control: the publisher puts
``hmac-sha256:<64 hex digits>`` of the payload bytes in the Zenoh sample's attachment, and
the service refuses a bearing whose attachment is missing or wrong.

The key never appears in logs, reprs or exception messages; only its path does.
"""

from __future__ import annotations

import binascii
import hashlib
import hmac
import logging
import os
import secrets
import stat
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

from robustloc.errors import ConfigError, SecurityError

logger = logging.getLogger(__name__)

KEY_LENGTH = 32
#: 2015-01-01T00:00:00Z, the MAVLink signing epoch, in Unix seconds
SIGNING_EPOCH = 1420070400
TIMESTAMP_SUFFIX = ".timestamp"


def clock_timestamp(now: float | None = None) -> int:
    """MAVLink signing timestamp of Unix time ``now`` (s): 10 us units since 2015-01-01."""
    now = time.time() if now is None else now
    return int(max(now - SIGNING_EPOCH, 0.0) * 100_000)


@dataclass(frozen=True)
class SigningConfig:
    """Signing policy of one link.

    key_file: path of the 32-byte secret (mode 0600). link_id: 0..255, MAVLink link id
    put in outgoing signatures. allow_unsigned: message names (e.g. "HEARTBEAT",
    "RADIO_STATUS") accepted without a valid signature; default none.
    timestamp_file: where the timestamp is persisted (default ``<key_file>.timestamp``).
    persist_interval: s between timestamp saves (<= 60).
    sign_outgoing: sign what this link sends.
    """

    key_file: str
    link_id: int = 0
    allow_unsigned: frozenset[str] = field(default_factory=frozenset)
    timestamp_file: str | None = None
    persist_interval: float = 30.0
    sign_outgoing: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "key_file", os.fspath(self.key_file))
        if isinstance(self.link_id, bool) or not isinstance(self.link_id, int) or not 0 <= self.link_id <= 255:
            raise ConfigError(f"signing link_id must be an integer 0..255, got {self.link_id!r}")
        if isinstance(self.allow_unsigned, str):
            raise ConfigError("allow_unsigned must be a collection of message names, not one string")
        object.__setattr__(self, "allow_unsigned", frozenset(n.upper() for n in self.allow_unsigned))
        if self.timestamp_file is None:
            object.__setattr__(self, "timestamp_file", self.key_file + TIMESTAMP_SUFFIX)
        else:
            object.__setattr__(self, "timestamp_file", os.fspath(self.timestamp_file))
        if not 0.0 < float(self.persist_interval) <= 60.0:
            raise ConfigError(f"persist_interval must be in (0, 60] s, got {self.persist_interval!r}")


def check_key_file_mode(path: str, what: str = "signing key file") -> None:
    """Raise :class:`SecurityError` unless ``path`` is a regular file readable by its owner
    only; the message calls it ``what`` (the flag's key: "bearing key file", ...)."""
    try:
        st = os.stat(path)
    except FileNotFoundError as exc:
        raise SecurityError(f"{what} {path!r} does not exist") from exc
    except OSError as exc:
        raise SecurityError(f"cannot stat {what} {path!r}: {exc.strerror}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise SecurityError(f"{what} {path!r} is not a regular file")
    if st.st_mode & 0o077:
        raise SecurityError(
            f"{what} {path!r} has mode {stat.S_IMODE(st.st_mode):04o}; it must be 0600 "
            f"(chmod 600 {path})"
        )


def load_key(path: str, what: str = "signing key file") -> bytes:
    """Read the 32-byte key from ``path`` (raw bytes or 64 hex digits) after the mode check;
    errors call it ``what``."""
    check_key_file_mode(path, what)
    try:
        with open(path, "rb") as fh:
            data = fh.read(4096)
    except OSError as exc:
        raise SecurityError(f"cannot read {what} {path!r}: {exc.strerror}") from exc
    if len(data) == KEY_LENGTH:
        return bytes(data)
    text = data.strip()
    if len(text) == 2 * KEY_LENGTH:
        try:
            return binascii.unhexlify(text)
        except (binascii.Error, ValueError):
            pass
    # do not echo the content: it may be (part of) a secret
    raise SecurityError(
        f"{what} {path!r} must hold {KEY_LENGTH} raw bytes or {2 * KEY_LENGTH} hex digits "
        f"(found {len(data)} bytes)"
    )


PAYLOAD_MAC_PREFIX = b"hmac-sha256:"
VEHICLE_FIELD = "{vehicle}"


def payload_mac(key: bytes, payload: bytes) -> bytes:
    """The attachment that authenticates ``payload``: ``hmac-sha256:`` + 64 hex digits."""
    return PAYLOAD_MAC_PREFIX + hmac.new(key, payload, hashlib.sha256).hexdigest().encode()


class PayloadKeys:
    """Per-vehicle keys for payload MACs (key files as for MAVLink signing: 32 bytes, 0600).

    ``template``: a key file path; ``{vehicle}`` in it is replaced by the vehicle id (one
    key per vehicle, e.g. ``/etc/robustloc/bearing-{vehicle}.key``), else every vehicle
    shares the one key. Every key of ``vehicles`` is loaded (and checked) at once.
    """

    def __init__(self, template: str, vehicles: Iterable[int]) -> None:
        self.template = os.fspath(template)
        self._keys = {int(v): _Secret(load_key(self.path(v), "bearing key file")) for v in vehicles}

    def path(self, vehicle: int) -> str:
        return self.template.replace(VEHICLE_FIELD, str(int(vehicle)))

    def sign(self, vehicle: int, payload: bytes) -> bytes:
        """The attachment to publish with ``payload`` of ``vehicle``."""
        return payload_mac(self._keys[vehicle], payload)

    def check(self, vehicle: int, payload: bytes, attachment: bytes | None) -> str | None:
        """None if ``attachment`` authenticates ``payload`` as ``vehicle``'s, else the
        counter name of why not: ``unsigned`` (no MAC) or ``bad_signature``."""
        key = self._keys.get(vehicle)
        if key is None:
            return "bad_signature"
        if not attachment or not attachment.startswith(PAYLOAD_MAC_PREFIX):
            return "unsigned"
        return None if hmac.compare_digest(attachment, payload_mac(key, payload)) else "bad_signature"

    def __repr__(self) -> str:
        return f"PayloadKeys(template={self.template!r}, vehicles={sorted(self._keys)})"


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's ``signing key <passphrase>`` / ``signing setup`` uses: SHA-256 of the ASCII text."""
    try:
        return hashlib.sha256(passphrase.encode("ascii")).digest()
    except UnicodeEncodeError as exc:
        raise SecurityError("signing passphrase must be ASCII (as MAVProxy requires)") from exc


def write_key_file(path: str, key: bytes, *, overwrite: bool = False) -> str:
    """Write ``key`` (32 bytes) to ``path`` with mode 0600; returns the path."""
    if len(key) != KEY_LENGTH:
        raise SecurityError(f"signing key must be {KEY_LENGTH} bytes")
    path = os.fspath(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError as exc:
        raise SecurityError(f"signing key file {path!r} already exists") from exc
    with os.fdopen(fd, "wb") as fh:
        fh.write(key)
    os.chmod(path, 0o600)
    logger.info("wrote signing key file %s", path)
    return path


def generate_key_file(path: str, *, overwrite: bool = False) -> str:
    """Write a fresh random 32-byte key to ``path`` with mode 0600 and return the path."""
    return write_key_file(path, secrets.token_bytes(KEY_LENGTH), overwrite=overwrite)


def read_saved_timestamp(path: str) -> int:
    """The timestamp saved at ``path``, or 0 if there is none or it is unreadable."""
    try:
        with open(path, encoding="ascii") as fh:
            return max(int(fh.read().strip() or 0), 0)
    except FileNotFoundError:
        return 0
    except (OSError, ValueError) as exc:
        logger.warning("ignoring unreadable signing timestamp file %s: %s", path, exc)
        return 0


def write_saved_timestamp(path: str, timestamp: int) -> None:
    """Atomically write ``timestamp`` to ``path`` (mode 0600)."""
    tmp = f"{path}.tmp.{os.getpid()}.{threading.get_ident()}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as fh:
        fh.write(f"{int(timestamp)}\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def message_ids(dialect: ModuleType, names: Iterable[str]) -> frozenset[int]:
    """MAVLink message ids of ``names`` in ``dialect``; unknown names raise ConfigError."""
    ids = set()
    for name in names:
        msgid = getattr(dialect, f"MAVLINK_MSG_ID_{name.upper()}", None)
        if not isinstance(msgid, int):
            raise ConfigError(f"allow_unsigned names unknown MAVLink message {name!r}")
        ids.add(msgid)
    return frozenset(ids)


class _Secret(bytes):
    """bytes whose repr/str never shows the content."""

    def __repr__(self) -> str:
        return "<secret>"

    __str__ = __repr__


def trust_timestamps_only_when_signed(mav: Any) -> None:
    """Make ``mav`` (a pymavlink MAVLink object) keep a stream's replay timestamp only from a
    frame whose signature matched. pymavlink's ``check_signature`` stores the timestamp of a
    frame for its (link id, system, component) stream *before* it checks the HMAC, so one
    frame signed with any key and a far-future timestamp would make every genuine frame of
    that stream a replay until the clock caught up (years); the MAVLink signing spec and
    ArduPilot's C library update it only after the signature checks out. Idempotent."""
    if getattr(mav, "_robustloc_checked_signature", False):
        return
    check = mav.check_signature

    def checked(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        stamps = mav.signing.stream_timestamps
        stream = (msgbuf[-13], src_system, src_component)
        before = stamps.get(stream)
        ok = check(msgbuf, src_system, src_component)
        if not ok:   # a forged or replayed frame leaves the stream as it was
            if before is None:
                stamps.pop(stream, None)
            else:
                stamps[stream] = before
        return ok

    mav.check_signature = checked
    mav._robustloc_checked_signature = True


def verify_only(config: SigningConfig, mav: Any, dialect: ModuleType) -> None:
    """Set ``mav`` up to check signatures with ``config``'s key (its ``allow_unsigned`` types
    admitted unsigned) without signing or saving a timestamp: a codec that only listens,
    to frames of other senders (:meth:`MavlinkLink.add_peer_callback`)."""
    allowed = message_ids(dialect, config.allow_unsigned)
    mav.signing.secret_key = _Secret(load_key(config.key_file))
    mav.signing.sign_outgoing = False
    mav.signing.link_id = config.link_id
    mav.signing.timestamp = clock_timestamp()
    mav.signing.allow_unsigned_callback = lambda _mav, msgid: msgid in allowed
    trust_timestamps_only_when_signed(mav)


class LinkSigner:
    """Signing state attached to one pymavlink ``MAVLink`` object.

    Call :meth:`before_send` before packing each message (raises the timestamp to the
    clock), :meth:`maybe_persist` periodically, :meth:`close` at the end. Thread-safety is
    the caller's (the link holds its lock around codec use).
    """

    def __init__(self, config: SigningConfig, mav: Any, dialect: ModuleType) -> None:
        self.config = config
        key = _Secret(load_key(config.key_file))
        self._allowed_ids = message_ids(dialect, config.allow_unsigned)
        saved = read_saved_timestamp(config.timestamp_file)  # type: ignore[arg-type]
        initial = max(clock_timestamp(), saved + 1)
        self._mav = mav
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = config.sign_outgoing
        mav.signing.link_id = config.link_id
        mav.signing.timestamp = initial
        mav.signing.allow_unsigned_callback = self._allow_unsigned
        trust_timestamps_only_when_signed(mav)
        self._last_persist = time.monotonic()
        self._closed = False
        logger.info("MAVLink signing on (key file %s, link_id %d, allow unsigned: %s, timestamp %d)",
                    config.key_file, config.link_id, sorted(config.allow_unsigned) or "none", initial)
        self.persist()

    def _allow_unsigned(self, mav: Any, msgid: int) -> bool:
        return msgid in self._allowed_ids

    @property
    def timestamp(self) -> int:
        return int(self._mav.signing.timestamp)

    def before_send(self) -> None:
        """Keep the outgoing timestamp at least the clock (pymavlink only adds 1 per frame)."""
        sig = self._mav.signing
        sig.timestamp = max(sig.timestamp, clock_timestamp())

    def persist(self) -> None:
        """Save the current timestamp beside the key."""
        try:
            write_saved_timestamp(self.config.timestamp_file, self.timestamp)  # type: ignore[arg-type]
        except OSError as exc:
            logger.warning("cannot save signing timestamp to %s: %s", self.config.timestamp_file, exc)
        self._last_persist = time.monotonic()

    def maybe_persist(self) -> None:
        if time.monotonic() - self._last_persist >= self.config.persist_interval:
            self.persist()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.persist()

    def __repr__(self) -> str:
        return f"LinkSigner(key_file={self.config.key_file!r}, link_id={self.config.link_id})"
