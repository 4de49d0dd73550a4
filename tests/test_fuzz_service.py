"""Property-based bad input on every Zenoh input key of the service.

Keys: ``<prefix>/<v>/bearing``, ``<prefix>/<v>/mavlink/out`` (raw frames through a real
:class:`MavlinkLink` parser), the ``config`` and ``mission`` queryables. For each
generated bad input: exactly one counted reason on diagnostics (at least one for random
bytes, which may hold several frames), the journal, the estimate and the vehicle state
unchanged; after every batch a valid input is processed normally.

CI: >= 10 000 generated inputs per key on :class:`ServiceCore` (in-memory outputs, real
SQLite journal), plus a smaller run per key over the real thing (Zenoh + Service).
``--nightly`` / ``ROBUSTLOC_NIGHTLY=1``: 10x more.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as M

from conftest import open_zenoh_pair, wait_until
from robustloc.bridges import keys
from robustloc.bridges.mavlink_link import MavlinkLink, new_mavlink
from robustloc.bridges.messages import Bearing, Diagnostics
from robustloc.errors import InputError
from robustloc.graphs.criteria import parse_criterion
from robustloc.service.config import MAX_CANDIDATES, MAX_SHOWN_CANDIDATES, RUNTIME_KEYS, ServiceConfig
from robustloc.service.core import DIAGNOSTICS_INTERVAL, ServiceCore
from robustloc.service.intake import FUTURE_TOLERANCE, MAX_PAYLOAD
from robustloc.service.daemon import Service
from robustloc.service.journal import Journal

CI_INPUTS = int(__import__("os").environ.get("FUZZ_N", 10_000))
BATCH = 50
LINK_REJECTS = ("bad_crc", "bad_signature", "unsigned_rejected", "unknown_id", "truncated", "garbage")
COUNTED = ("mavlink.wrong_system", "mavlink.telemetry_out_of_order", "mavlink.unknown_vehicle",
           "bearing.already_journaled", "bearing.already_held", "bearing.before_position")
TALLY: Counter = Counter()   # inputs tried per key (printed in the summary test)


def n_examples(nightly: bool) -> int:
    return (10 if nightly else 1) * CI_INPUTS // BATCH


def fuzz_settings(nightly: bool):
    return settings(max_examples=n_examples(nightly), deadline=None, derandomize=not nightly,
                    suppress_health_check=list(HealthCheck), database=None)


class FakeOutputs:
    def __init__(self) -> None:
        self.published: Counter = Counter()
        self.diagnostics: list[Diagnostics] = []   # as published, decoded
        self.sent: list = []
        self.order: list[str] = []   # calls in order: "send TYPE", "commands_sent", or the topic published

    def publish(self, topic: str, payload: bytes) -> None:
        self.published[topic] += 1
        self.order.append(topic)
        if topic == "diagnostics":
            self.diagnostics.append(Diagnostics.from_bytes(payload))

    def send(self, vehicle: int, msg) -> None:
        self.sent.append((vehicle, msg))
        self.order.append(f"send {msg.get_type()}")

    def commands_sent(self) -> None:
        self.order.append("commands_sent")


class Rig:
    """A ServiceCore for vehicles 1 and 2 (2 never reports), vehicle 1's frames parsed by a
    real gcs-side MavlinkLink; a vehicle clock ``t`` and believed position."""

    def __init__(self, tmp_path: Path, session: zenoh.Session) -> None:
        self.config = ServiceConfig(vehicles=(1, 2), journal=str(tmp_path / "journal.db"), autostart=False,
                                    candidates=36, refine=False, max_steps=0)
        self.journal = Journal(self.config.journal)
        self.out = FakeOutputs()
        self.now = 100.0
        self.core = ServiceCore(self.config, self.journal, self.out, clock=lambda: self.now)
        self.link = MavlinkLink(session, 1, side="gcs", source_system=255, source_component=191)
        self.link.add_callback(lambda msg: self.core.handle_mavlink(1, msg, self.now))
        self.core.counter_sources.append(
            lambda: {f"link.1.{k}": n for k, n in self.link.stats.items() if k in LINK_REJECTS})
        self.mav = new_mavlink(1, 1)
        self.t, self.x, self.y = 1.0, 0.0, 0.0
        self.accepted: list[bytes] = []
        self.feed(self.frame(self.mav.heartbeat_encode(10, 3, 0, 0, 4)))
        self.valid_bearing()

    def close(self) -> None:
        self.link.close()
        self.journal.close()

    def frame(self, msg) -> bytes:
        return bytes(msg.pack(self.mav))

    def feed(self, data: bytes) -> None:
        self.link._handle(data)   # the link's own parser, synchronously (its Zenoh callback only queues)

    def telemetry(self) -> None:
        self.t = round(self.t + 0.1, 3)
        self.x += 0.01
        self.feed(self.frame(self.mav.local_position_ned_encode(int(round(self.t * 1000)), self.x, self.y, 0, 0, 0, 0)))

    def valid_bearing(self) -> None:
        """Move, take a bearing: processed normally (odometry + bearing + update journaled)."""
        self.telemetry()
        n_journal, n_bearings = self.journal.count(), len(self.core.est.bearings)
        b = Bearing(vehicle=1, time=self.t, azimuth=math.atan2(1.0 - self.y, -self.x), frame="world", sigma=0.1)
        self.now += 0.01
        self.core.handle_bearing_payload(1, b.to_bytes(), self.now)
        self.core.flush(self.now)
        assert len(self.core.est.bearings) == n_bearings + 1
        assert self.journal.count() >= n_journal + 2   # (odometry,) bearing, update
        self.accepted = (self.accepted + [b.to_bytes()])[-8:]

    def fingerprint(self) -> tuple:
        """The state a bad input must leave alone. The journal: nothing sent to its writer
        (a write is pending, deferred or appended); the SQLite file's own count is compared
        once a batch (:func:`batch`), a round trip to the writer per input being most of
        the cost of an input."""
        core, j = self.core, self.journal
        vs = core.vehicles[1]
        return ((j.appended, j.deferred, len(j._pending)), len(core.est.bearings), id(core.snapshot), len(core._staged),
                tuple(len(v.held) for v in core.vehicles.values()), tuple(vs.telemetry[-1]), len(vs.telemetry),
                vs.yaw, vs.mode, vs.armed, vs.link, core.config, core.mission, vs.last_bearing_time)

    def counted(self, counters: dict[str, int] | None = None) -> int:
        """Refusals counted so far: in ``counters`` (a diagnostics message's), else in the
        counters diagnostics would carry (without building the message per input)."""
        c = self.core.all_counters() if counters is None else counters
        return sum(n for k, n in c.items() if k.startswith(("rejected.", "link.")) or k in COUNTED)


@pytest.fixture
def rig(tmp_path, zenoh_session):
    r = Rig(tmp_path, zenoh_session)
    try:
        yield r
    finally:
        r.close()


@contextmanager
def batch(rig: Rig, specs):
    """A batch of bad inputs (each through :func:`check_bad`): the journal's SQLite file has
    the rows it had, and a diagnostics message counts every refusal of the batch."""
    rows, counted = rig.journal.count(), rig.counted()
    yield
    assert rig.journal.count() == rows, specs
    assert rig.counted(rig.core.diagnostics().counters) - counted == rig.counted() - counted >= len(specs), specs


def check_bad(rig: Rig, key: str, apply, spec, exactly_one: bool = True) -> None:
    before, counted = rig.fingerprint(), rig.counted()
    rig.now += 0.001
    result = apply()
    rig.core.flush(rig.now)
    assert rig.fingerprint() == before, (key, spec)
    got = rig.counted() - counted
    assert (got == 1) if exactly_one else (got >= 1), (key, spec, got)
    TALLY[key] += 1
    return result


def test_a_flood_of_refusals_is_coalesced_on_diagnostics_and_counted_exactly(rig):
    """The first refusal of a burst is published at once; the rest of its key within
    DIAGNOSTICS_INTERVAL s go out in one message carrying how many they were; another
    key's first refusal is not held back; the counters are exact throughout."""
    core, out = rig.core, rig.out
    core.tick(rig.now)
    assert not core._suppressed
    sent, c0 = len(out.diagnostics), core.counters["rejected.bearing"]
    for i in range(1000):
        core.handle_bearing_payload(1, b"{not json %d" % i, rig.now)
    assert len(out.diagnostics) == sent + 1   # the first, at once
    first = out.diagnostics[-1]
    assert first.counters["rejected.bearing"] == c0 + 1 and first.suppressed == {}
    assert first.last_rejections[-1].reason.startswith("undecodable")
    assert core.counters["rejected.bearing"] == c0 + 1000   # every one counted
    rig.now += 0.5 * DIAGNOSTICS_INTERVAL
    core.tick(rig.now)
    assert len(out.diagnostics) == sent + 1   # within the interval: held
    rig.now += 0.51 * DIAGNOSTICS_INTERVAL
    core.tick(rig.now)
    assert len(out.diagnostics) == sent + 2
    tail = out.diagnostics[-1]
    assert tail.suppressed == {"bearing": 999} and tail.counters["rejected.bearing"] == c0 + 1000
    assert tail.last_rejections[-1].reason.startswith("undecodable")
    # another kind right after: its own first refusal goes out at once, with its reason
    rig.now += 0.1 * DIAGNOSTICS_INTERVAL
    assert core.request("config", b'{"candidates": -1}')["ok"] is False
    assert len(out.diagnostics) == sent + 3 and out.diagnostics[-1].suppressed == {}
    assert out.diagnostics[-1].last_rejections[-1].key == "config"
    core.handle_bearing_payload(77, Bearing(vehicle=77, time=1.0, azimuth=0.0, frame="world", sigma=0.1).to_bytes(),
                                rig.now)
    assert len(out.diagnostics) == sent + 3   # bearing's interval has not passed: held
    rig.now += DIAGNOSTICS_INTERVAL
    core.tick(rig.now)
    assert len(out.diagnostics) == sent + 4 and out.diagnostics[-1].suppressed == {"bearing": 1}
    assert out.diagnostics[-1].last_rejections[-1].reason == "unknown vehicle 77"
    # each refusal is either a message's first or counted in one's suppressed: none lost
    published = out.diagnostics[sent:]
    assert 1 + sum(d.suppressed.get("bearing", 0) for d in published) == core.counters["rejected.bearing"] - c0
    assert out.diagnostics[-1].counters["rejected.config"] == core.counters["rejected.config"] == 1
    rig.now += DIAGNOSTICS_INTERVAL
    core.tick(rig.now)
    assert len(out.diagnostics) == sent + 4   # nothing held: nothing more
    core.diagnostics_interval = 0.0   # 0: one message per refusal
    for i in range(5):
        core.handle_bearing_payload(1, b"[", rig.now)
    assert len(out.diagnostics) == sent + 9


# ------------------------------------------------------------------------------ strategies

json_scalar = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                        st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=20))
json_value = st.recursive(json_scalar, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                              st.dictionaries(st.text(max_size=8), kids, max_size=4)),
                          max_leaves=8)
not_object = json_value.filter(lambda v: not isinstance(v, dict))
not_number = st.one_of(st.none(), st.booleans(), st.text(max_size=10), st.lists(json_scalar, max_size=3),
                       st.dictionaries(st.text(max_size=5), json_scalar, max_size=2))
BAD_TOKENS = ("NaN", "Infinity", "-Infinity", "1e400", "-1e400")
HUGE = st.sampled_from(("1e300", "-1e300", "1.7976931348623157e308", str(2**80)))

bearing_spec = st.one_of(
    st.tuples(st.just("bytes"), st.binary(min_size=0, max_size=600)),
    st.tuples(st.just("text"), st.text(max_size=200)),
    st.tuples(st.just("truncated"), st.floats(0, 0.999)),
    st.tuples(st.just("oversized"), st.integers(MAX_PAYLOAD, 2 * MAX_PAYLOAD)),
    st.tuples(st.just("nested"), st.integers(20_000, 30_000)),   # under 64 KiB, deeper than Python's stack
    st.tuples(st.just("not_object"), not_object),
    st.tuples(st.just("wrong_type"), st.sampled_from(("time", "azimuth", "sigma", "vehicle")), not_number),
    st.tuples(st.just("wrong_type"), st.sampled_from(("frame", "sensor")),
              st.one_of(st.integers(), st.lists(json_scalar, max_size=2), st.booleans())),
    st.tuples(st.just("wrong_type"), st.just("frame"), st.text(max_size=8).filter(lambda s: s not in ("world", "body"))),
    st.tuples(st.just("wrong_type"), st.just("seq"), st.one_of(st.floats(0.01, 0.99), st.text(max_size=5),
                                                                  st.integers(max_value=-1), st.integers(min_value=2**63))),
    st.tuples(st.just("wrong_type"), st.just("type"), json_value.filter(lambda v: v != "bearing")),
    st.tuples(st.just("wrong_type"), st.just("schema"), json_value.filter(lambda v: v != 1 or isinstance(v, bool))),
    st.tuples(st.just("token"), st.sampled_from(("time", "azimuth", "sigma", "vehicle", "seq")),
              st.one_of(st.sampled_from(BAD_TOKENS), HUGE)),
    st.tuples(st.just("missing"), st.sampled_from(("time", "azimuth", "sigma", "vehicle", "frame", "type", "schema"))),
    st.tuples(st.just("sigma"), st.one_of(st.floats(max_value=0.0, allow_nan=False), st.floats(3.1416, 1e300),
                                           st.floats(0, 9e-10, exclude_min=True))),
    st.tuples(st.just("unknown_vehicle"), st.one_of(st.just(0), st.integers(3, 255))),
    st.tuples(st.just("no_position"), st.just(2)),
    st.tuples(st.just("key_mismatch"), st.sampled_from((2, -1, 200))),
    st.tuples(st.just("duplicate"), st.integers(0, 7)),
    st.tuples(st.just("out_of_order"), st.floats(1e-3, 1e6)),
    st.tuples(st.just("future"), st.floats(1e-3, 1e300)),
)


def bearing_payload(rig: Rig, spec) -> tuple[int, bytes]:
    kind, arg = spec[0], spec[1]
    base = {"type": "bearing", "schema": 1, "vehicle": 1, "time": rig.t, "azimuth": 0.3, "frame": "world",
            "sigma": 0.1, "sensor": "goniometer", "seq": 1}
    dumps = lambda d: json.dumps(d).encode()   # noqa: E731
    if kind == "bytes":
        return 1, arg
    if kind == "text":
        return 1, arg.encode()
    if kind == "truncated":
        full = dumps(base)
        return 1, full[:int(arg * len(full))]
    if kind == "oversized":
        return 1, dumps(dict(base, pad="x" * arg))
    if kind == "nested":
        return 1, dumps(dict(base, pad="@NEST@")).replace(b'"@NEST@"', b"[" * arg + b"]" * arg)
    if kind == "not_object":
        return 1, dumps(arg)
    if kind == "wrong_type":
        return 1, dumps(dict(base, **{arg: spec[2]}))
    if kind == "token":
        return 1, dumps(dict(base, **{arg: "@TOKEN@"})).replace(b'"@TOKEN@"', spec[2].encode())
    if kind == "missing":
        return 1, dumps({k: v for k, v in base.items() if k != arg})
    if kind == "sigma":
        return 1, dumps(dict(base, sigma=arg))
    if kind == "unknown_vehicle":
        return arg, dumps(dict(base, vehicle=arg))
    if kind == "no_position":
        return 2, dumps(dict(base, vehicle=2))
    if kind == "key_mismatch":
        return arg, dumps(base)
    if kind == "duplicate":
        return 1, rig.accepted[arg % len(rig.accepted)]
    if kind == "out_of_order":
        return 1, dumps(dict(base, time=rig.core.vehicles[1].last_bearing_time - rig.config.reorder_window - arg))
    if kind == "future":
        return 1, dumps(dict(base, time=rig.t + FUTURE_TOLERANCE + arg))
    raise AssertionError(kind)


def test_fuzz_bearing_key(rig, nightly):
    @fuzz_settings(nightly)
    @given(st.lists(bearing_spec, min_size=BATCH, max_size=BATCH))
    def run(specs):
        with batch(rig, specs):
            for spec in specs:
                key_vehicle, payload = bearing_payload(rig, spec)
                check_bad(rig, "bearing", lambda: rig.core.handle_bearing_payload(key_vehicle, payload, rig.now), spec)
        rig.valid_bearing()

    run()
    c = rig.core.counters
    assert c["rejected.bearing"] > 0 and c["bearing.already_journaled"] > 0
    assert TALLY["bearing"] >= n_examples(nightly) * BATCH


# ------------------------------------------------------------------------------ MAVLink out

def _encode(mav, kind: str, rig: Rig, a: float = 0.0, b: float = 0.0):
    ms = int(round(rig.t * 1000))
    if kind == "position":
        return mav.local_position_ned_encode(ms, a, b, 0, 0, 0, 0)
    if kind == "attitude":
        return mav.attitude_encode(ms, 0, 0, a, 0, 0, 0)
    return mav.heartbeat_encode(10, 3, 0, 0, 4)


finite32 = st.floats(-1e6, 1e6, allow_nan=False, width=32)
bad_coord = st.one_of(st.sampled_from((math.nan, math.inf, -math.inf)),
                      st.floats(1.0001e7, 3e38), st.floats(-3e38, -1.0001e7))
mavlink_spec = st.one_of(
    st.tuples(st.just("bytes"), st.binary(min_size=1, max_size=600)),
    st.tuples(st.just("truncated"), st.sampled_from(("position", "attitude", "heartbeat")), st.floats(0, 0.999)),
    st.tuples(st.just("bad_crc"), st.sampled_from(("position", "attitude", "heartbeat")), st.integers(1, 10_000),
              st.integers(1, 255)),
    st.tuples(st.just("wrong_system"), st.sampled_from(("position", "attitude", "heartbeat")),
              st.integers(2, 255)),
    st.tuples(st.just("bad_position"), st.one_of(st.tuples(bad_coord, finite32), st.tuples(finite32, bad_coord))),
    st.tuples(st.just("stale_position"), st.integers(1, 1000)),
    st.tuples(st.just("future_position"), st.integers(1, 10_000_000)),
    st.tuples(st.just("bad_attitude"), st.one_of(st.sampled_from((math.nan, math.inf, -math.inf)),
                                                 st.floats(6.3, 3e38), st.floats(-3e38, -6.3))),
    st.tuples(st.just("unknown_id"), st.integers(10_000, 2**24 - 1), st.binary(min_size=0, max_size=40)),
)


def mavlink_frame(rig: Rig, spec) -> tuple[bytes, bool]:
    """(data, exactly one counted reason)."""
    kind = spec[0]
    if kind == "bytes":
        return spec[1], False
    if kind == "truncated":
        full = rig.frame(_encode(rig.mav, spec[1], rig, rig.x, rig.y))
        return full[:max(1, int(spec[2] * len(full)))], True
    if kind == "bad_crc":
        full = bytearray(rig.frame(_encode(rig.mav, spec[1], rig, rig.x, rig.y)))
        i = 1 + spec[2] % (len(full) - 1)    # anything but the magic byte
        full[i] ^= spec[3]
        return bytes(full), False            # a flipped length byte may leave garbage behind
    if kind == "wrong_system":
        other = new_mavlink(spec[2], 1)
        return bytes(_encode(other, spec[1], rig, rig.x, rig.y).pack(other)), True
    if kind == "bad_position":
        return rig.frame(_encode(rig.mav, "position", rig, *spec[1])), True
    if kind == "stale_position":
        ms = int(round(rig.t * 1000)) - spec[1]
        return rig.frame(rig.mav.local_position_ned_encode(ms, rig.x, rig.y, 0, 0, 0, 0)), True
    if kind == "future_position":
        ms = int(round(rig.t * 1000)) + 3_600_000 + spec[1]
        return rig.frame(rig.mav.local_position_ned_encode(ms, rig.x, rig.y, 0, 0, 0, 0)), True
    if kind == "bad_attitude":
        return rig.frame(_encode(rig.mav, "attitude", rig, spec[1])), True
    if kind == "unknown_id":
        msgid, payload = spec[1], spec[2]
        if msgid in M.mavlink_map:
            msgid = 2**24 - 1
        hdr = bytes([0xFD, len(payload), 0, 0, 0, 1, 1]) + msgid.to_bytes(3, "little")
        return hdr + payload + b"\x00\x00", True
    raise AssertionError(kind)


def test_fuzz_mavlink_out_key(rig, nightly):
    @fuzz_settings(nightly)
    @given(st.lists(mavlink_spec, min_size=BATCH, max_size=BATCH))
    def run(specs):
        with batch(rig, specs):
            for spec in specs:
                data, one = mavlink_frame(rig, spec)
                check_bad(rig, "mavlink/out", lambda: rig.feed(data), spec, exactly_one=one)
        rig.valid_bearing()   # a valid position sample, then a bearing at it

    run()
    c = rig.core.diagnostics().counters
    assert c["rejected.mavlink"] > 0 and c["mavlink.wrong_system"] > 0
    assert c["link.1.bad_crc"] > 0 and c["link.1.garbage"] > 0 and c["link.1.truncated"] > 0
    assert TALLY["mavlink/out"] >= n_examples(nightly) * BATCH


# ------------------------------------------------------------------------------ queryables

def _wrong_config_value(key: str):
    if key in ("refine", "guard"):
        return st.one_of(st.integers(), st.text(max_size=5), st.none(), st.floats(allow_nan=False))
    if key == "criterion":
        return st.one_of(st.integers(), st.none(), st.booleans(), st.lists(st.text(max_size=3), max_size=2),
                         st.text(max_size=12).filter(_not_a_criterion))
    if key == "candidates":
        return st.one_of(not_number, st.integers(max_value=7), st.integers(min_value=100_001),
                         st.floats(allow_nan=False))
    if key == "max_steps":
        return st.one_of(not_number, st.integers(max_value=-1), st.floats(allow_nan=False))
    # step, covariance_budget: numbers >= 0 (step <= 1e4)
    bad = st.floats(max_value=-1e-9, allow_nan=False)
    if key == "step":
        bad = st.one_of(bad, st.floats(1e4 + 1, 1e308))
    return st.one_of(not_number, bad)


def _not_a_criterion(text: str) -> bool:
    try:
        parse_criterion(text)
    except InputError:
        return True
    return False

config_spec = st.one_of(
    st.tuples(st.just("bytes"), st.binary(min_size=1, max_size=400)),
    st.tuples(st.just("truncated"), st.floats(0.01, 0.99)),
    st.tuples(st.just("oversized"), st.integers(MAX_PAYLOAD, 2 * MAX_PAYLOAD)),
    st.tuples(st.just("not_object"), not_object),
    st.tuples(st.just("empty"), st.just({})),
    st.tuples(st.just("unknown_key"), st.text(min_size=1, max_size=12).filter(lambda k: k not in RUNTIME_KEYS),
              json_scalar),
    st.tuples(st.just("not_runtime"), st.sampled_from(("journal", "vehicles", "prefix", "system_id", "lag",
                                                       "zenoh_listen", "signing_key")), json_scalar),
    st.tuples(st.just("token"), st.sampled_from(RUNTIME_KEYS), st.sampled_from(BAD_TOKENS)),
    *[st.tuples(st.just("wrong_type"), st.just(k), _wrong_config_value(k)) for k in RUNTIME_KEYS],
)


def config_payload(spec) -> bytes:
    kind = spec[0]
    good = json.dumps({"candidates": 90}).encode()
    if kind == "bytes":
        return spec[1]
    if kind == "truncated":
        return good[:max(1, int(spec[1] * len(good)))]
    if kind == "oversized":
        return json.dumps({"candidates": 90, "pad": "x" * spec[1]}).encode()
    if kind in ("not_object", "empty"):
        return json.dumps(spec[1]).encode()
    if kind in ("unknown_key", "not_runtime", "wrong_type"):
        return json.dumps({spec[1]: spec[2]}).encode()
    if kind == "token":
        return f'{{"{spec[1]}": {spec[2]}}}'.encode()
    raise AssertionError(kind)


def test_fuzz_config_queryable(rig, nightly):
    values = iter(range(10**9))

    @fuzz_settings(nightly)
    @given(st.lists(config_spec, min_size=BATCH, max_size=BATCH))
    def run(specs):
        with batch(rig, specs):
            for spec in specs:
                payload = config_payload(spec)
                reply = check_bad(rig, "config", lambda: rig.core.request("config", payload), spec)
                assert reply["ok"] is False and reply["error"], spec
        n = rig.journal.count()
        cand = 8 + next(values) % 1000
        reply = rig.core.request("config", json.dumps({"candidates": cand}).encode())
        assert reply["ok"] is True and rig.core.config.candidates == cand
        assert rig.journal.count() == n + 1

    run()
    assert TALLY["config"] >= n_examples(nightly) * BATCH


def test_plan_candidates_past_one_a_degree_are_refused_counted_and_change_nothing(rig):
    specs = (MAX_SHOWN_CANDIDATES + 1, MAX_CANDIDATES)
    with batch(rig, specs):
        for bad in specs:
            payload = json.dumps({"plan_candidates": bad}).encode()
            reply = check_bad(rig, "config", lambda: rig.core.request("config", payload), bad)
            assert reply["ok"] is False and f"0..{MAX_SHOWN_CANDIDATES}" in reply["error"]
            assert "\n" not in reply["error"]
    reply = rig.core.request("config", json.dumps({"plan_candidates": MAX_SHOWN_CANDIDATES}).encode())
    assert reply["ok"] is True and rig.core.config.plan_candidates == MAX_SHOWN_CANDIDATES


mission_spec = st.one_of(
    st.tuples(st.just("bytes"), st.binary(min_size=1, max_size=400)),
    st.tuples(st.just("truncated"), st.floats(0.01, 0.99)),
    st.tuples(st.just("oversized"), st.integers(MAX_PAYLOAD, 2 * MAX_PAYLOAD)),
    st.tuples(st.just("not_object"), not_object),
    st.tuples(st.just("wrong_type"), st.one_of(st.integers(), st.booleans(), st.floats(allow_nan=False),
                                               st.lists(json_scalar, max_size=3),
                                               st.dictionaries(st.text(max_size=4), json_scalar, max_size=2))),
    st.tuples(st.just("unknown"), st.text(max_size=20).filter(
        lambda s: s not in ("", "status", "start", "resume", "pause", "stop"))),
    st.tuples(st.just("token"), st.sampled_from(BAD_TOKENS)),
    st.tuples(st.just("not_now"), st.just("pause")),   # the mission is stopped: nothing to pause
    # a config change sent to the mission key, or a typo: refused, not answered as a status
    st.tuples(st.just("unknown_field"), st.text(min_size=1, max_size=12).filter(lambda s: s not in ("command", "vehicle"))),
    st.tuples(st.just("nested"), st.integers(20_000, 30_000)),
)


def mission_payload(spec) -> bytes:
    kind = spec[0]
    good = json.dumps({"command": "stop"}).encode()
    if kind == "bytes":
        return spec[1]
    if kind == "truncated":
        return good[:max(1, int(spec[1] * len(good)))]
    if kind == "oversized":
        return json.dumps({"command": "stop", "pad": "x" * spec[1]}).encode()
    if kind == "not_object":
        return json.dumps(spec[1]).encode()
    if kind in ("wrong_type", "unknown", "not_now"):
        return json.dumps({"command": spec[1]}).encode()
    if kind == "token":
        return f'{{"command": {spec[1]}}}'.encode()
    if kind == "unknown_field":
        return json.dumps({"command": "status", spec[1]: 1}).encode()
    if kind == "nested":
        return b'{"command": ' + b"[" * spec[1] + b"]" * spec[1] + b"}"
    raise AssertionError(kind)


def test_fuzz_mission_queryable(rig, nightly):
    assert rig.core.request("mission", b'{"command": "stop"}')["ok"]

    @fuzz_settings(nightly)
    @given(st.lists(mission_spec, min_size=BATCH, max_size=BATCH))
    def run(specs):
        with batch(rig, specs):
            for spec in specs:
                payload = mission_payload(spec)
                reply = check_bad(rig, "mission", lambda: rig.core.request("mission", payload), spec)
                assert reply["ok"] is False and reply["error"], spec
        n = rig.journal.count()   # valid commands right after: each a transition, journaled
        assert rig.core.request("mission", b'{"command": "start"}')["mission"]["state"] == "running"
        reply = rig.core.request("mission", b'{"command": "stop"}')
        assert reply["ok"] is True and reply["mission"]["state"] == "stopped"
        assert rig.journal.count() == n + 2

    run()
    assert TALLY["mission"] >= n_examples(nightly) * BATCH


# ------------------------------------------------------------------------------ the real thing

def test_fuzz_every_key_over_zenoh(tmp_path, nightly):
    """A smaller run per key through a real Service on a real Zenoh pair: bad samples on
    bearing and mavlink/out, bad requests on config and mission; counted on diagnostics,
    journal unchanged, and a valid input afterwards is processed."""
    per_key = 5000 if nightly else 1000
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "journal.db"), autostart=False)
    diags = []
    sub = pair.b.declare_subscriber(keys.diagnostics("robustloc"), lambda s: diags.append(json.loads(
        s.payload.to_bytes())))
    mav = new_mavlink(1, 1)
    block = zenoh.CongestionControl.BLOCK   # the default (DROP) sheds a burst of 100 kB samples
    out_pub = pair.b.declare_publisher(keys.mavlink_out("robustloc", 1), congestion_control=block)
    bearing_pub = pair.b.declare_publisher(keys.bearing("robustloc", 1), congestion_control=block)
    try:
        with Service(config, session=pair.a) as svc:
            assert wait_until(lambda: out_pub.matching_status.matching and bearing_pub.matching_status.matching, 5)
            # vehicle 1 appears at t = 1 s
            out_pub.put(bytes(mav.local_position_ned_encode(1000, 0.0, 0.0, 0, 0, 0, 0).pack(mav)))
            out_pub.put(bytes(mav.attitude_encode(1000, 0, 0, 0.0, 0, 0, 0).pack(mav)))   # its heading
            assert wait_until(lambda: svc.core.vehicles[1].registered, 5)
            rig_like = type("R", (), {})()
            rig_like.t, rig_like.x, rig_like.y, rig_like.accepted, rig_like.mav = 1.0, 0.0, 0.0, [b"{}"], mav
            rig_like.config, rig_like.core = config, svc.core
            rig_like.frame = lambda msg: bytes(msg.pack(mav))
            with Journal(config.journal) as j:
                n0 = j.count()
            rng_specs = {
                "bearing": [s for s in _examples(bearing_spec, per_key)
                            if s[0] not in ("duplicate", "out_of_order", "no_position", "key_mismatch")],
                "mavlink/out": [s for s in _examples(mavlink_spec, per_key) if s[0] != "stale_position"],
                "config": _examples(config_spec, per_key),
                "mission": [s for s in _examples(mission_spec, per_key) if s[0] != "not_now"],
            }
            c0 = Counter(svc.core.diagnostics().counters)
            for spec in rng_specs["bearing"]:
                bearing_pub.put(bearing_payload(rig_like, spec)[1])
            for spec in rng_specs["mavlink/out"]:
                out_pub.put(mavlink_frame(rig_like, spec)[0])
            replies = []
            t_query = time.monotonic()
            for name in ("config", "mission"):
                for spec in rng_specs[name]:
                    payload = config_payload(spec) if name == "config" else mission_payload(spec)
                    got = list(pair.b.get(keys.service_queryable("robustloc", name), payload=payload, timeout=5.0))
                    replies.append(json.loads(got[0].ok.payload.to_bytes()))

            print(f"queries: {time.monotonic() - t_query:.2f} s")

            def counted(name):
                c = Counter(svc.core.diagnostics().counters)
                if name == "mavlink/out":
                    return sum(c[k] - c0[k] for k in c if k.startswith("link.1.") or k in (
                        "rejected.mavlink", "mavlink.wrong_system"))
                return c[f"rejected.{name}"] - c0[f"rejected.{name}"]

            for name in ("bearing", "config", "mission"):
                assert wait_until(lambda: counted(name) >= len(rng_specs[name]), 10), (name, counted(name))
                assert counted(name) == len(rng_specs[name]), name
            assert wait_until(lambda: counted("mavlink/out") >= len(rng_specs["mavlink/out"]), 10)
            assert all(r["ok"] is False for r in replies)
            with Journal(config.journal) as j:
                assert j.count() == n0   # nothing journaled
            assert svc.core.vehicles[1].telemetry[-1] == (1.0, 0.0, 0.0)
            # the diagnostics topic carried the counts
            assert wait_until(lambda: diags and diags[-1]["counters"].get("rejected.bearing", 0)
                              >= len(rng_specs["bearing"]), 5)
            # valid inputs right after: processed normally
            out_pub.put(bytes(mav.local_position_ned_encode(1100, 0.01, 0.0, 0, 0, 0, 0).pack(mav)))
            assert wait_until(lambda: svc.core.vehicles[1].telemetry_time == 1.1, 5)
            bearing_pub.put(Bearing(vehicle=1, time=1.1, azimuth=1.5, frame="world", sigma=0.1).to_bytes())
            assert wait_until(lambda: len(svc.core.est.bearings) == 1, 5)
            ok = list(pair.b.get(keys.service_queryable("robustloc", "config"), payload=b'{"candidates": 45}',
                                 timeout=5.0))
            assert json.loads(ok[0].ok.payload.to_bytes())["ok"] is True
            ok = list(pair.b.get(keys.service_queryable("robustloc", "mission"), payload=b'{"command": "stop"}',
                                 timeout=5.0))
            assert json.loads(ok[0].ok.payload.to_bytes())["mission"]["state"] == "stopped"
            for name, specs in rng_specs.items():
                TALLY[f"zenoh {name}"] += len(specs)
    finally:
        sub.undeclare()
        pair.b.close()
        pair.a.close()


def _examples(strategy, n: int) -> list:
    out: list = []

    @settings(max_examples=n, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
    @given(strategy)
    def collect(x):
        out.append(x)

    collect()
    return out[:n]
