"""Hostile requests through real Zenoh, as a client written from docs/api.md alone would
send them by mistake or on purpose: deep nesting, huge numbers, NaN/Infinity, duplicate
keys, wrong types, very long strings and names, thousands of keys, unicode, binary
payloads and attachments, selectors with odd parameters, and floods of gets.

The standard (docs/reliability.md#bad-input): each is answered by one reply, a refusal
``{"ok": false, "error": ...}`` whose error is one short line (a value the sender chose is
named, not echoed), counted once under its key's ``rejected.<key>``, with no change of
config, mission or journal; and what diagnostics carries stays small however long the
refused values were. tests/test_fuzz_service.py covers the shapes of each key's input on
the core; this file covers what only the real thing shows (replies, selectors,
attachments, concurrency) and the size of what is echoed.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator

import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import open_zenoh_pair, wait_service_reachable, wait_until, worker_held
from robustloc.bridges import keys
from robustloc.errors import REASON_CHARS
from robustloc.service.config import ServiceConfig
from robustloc.service.daemon import Service
from robustloc.service.intake import MAX_PAYLOAD
from robustloc.service.worker import MAX_REQUESTS, URGENT_RESERVE

#: an error reply's text at most: a kept reason and the elision's note of its length
MAX_ERROR = REASON_CHARS + 40
COMMANDS = ("", "status", "start", "resume", "pause", "stop")
#: a value that is no runtime config value of any key (a criterion's name included)
foreign_text = st.text(st.characters(codec="utf-8"), max_size=40).filter(lambda s: "-" not in s)
long_text = st.builds(lambda c, n: c * n, st.characters(codec="utf-8", exclude_characters="-"),
                      st.integers(2_000, 20_000))


def nest(depth: int, inner: str = "1") -> str:
    return "[" * depth + inner + "]" * depth


#: (queryable, payload) pairs every one of which must be refused
hostile = st.one_of(
    # deep nesting under a valid key: past the decoder's stack, or within it but a wrong type
    st.tuples(st.sampled_from(("config", "mission")), st.integers(1, 30_000).map(
        lambda d: ('{"candidates": %s}' % nest(d)).encode())),
    # huge numbers: beyond float (read as inf), beyond int's text limit, a float where an int goes
    st.tuples(st.just("config"), st.sampled_from(
        [(k, t) for k in ("candidates", "step", "max_steps", "covariance_budget", "plan_candidates")
         for t in ("1e400", "-1e400", "9" * 5000, "-" + "9" * 4400, "9" * 400)]
        + [(k, t) for k in ("candidates", "max_steps", "plan_candidates") for t in ("1e308", "1.5", "4.9e-324")]
        + [("step", "4.9e-324"), ("step", "1e308"), ("covariance_budget", "-4.9e-324")]).map(
        lambda kv: ('{"%s": %s}' % kv).encode())),
    # NaN / Infinity tokens anywhere
    st.tuples(st.sampled_from(("config", "mission")), st.tuples(
        st.sampled_from(("candidates", "step", "command", "vehicle")),
        st.sampled_from(("NaN", "Infinity", "-Infinity", "[NaN]", '{"a": Infinity}'))).map(
        lambda kv: ('{"%s": %s}' % kv).encode())),
    # a name given twice, each value valid on its own
    st.tuples(st.just("config"), st.just(b'{"candidates": 90, "candidates": 90}')),
    st.tuples(st.just("mission"), st.just(b'{"command": "status", "command": "stop"}')),
    # wrong types of valid keys
    st.tuples(st.just("config"), st.tuples(
        st.sampled_from(("criterion", "candidates", "step", "refine", "guard", "max_steps")),
        st.one_of(st.none(), st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(),
                                                                                 max_size=2))).map(
        lambda kv: json.dumps({kv[0]: kv[1]}).encode())),
    st.tuples(st.just("mission"), st.one_of(st.integers(), st.booleans(), st.none(), st.lists(st.text(max_size=4),
                                                                                              max_size=2)).map(
        lambda v: json.dumps({"command": v}).encode())),
    # very long strings as a value, as a command, as a name
    st.tuples(st.just("config"), long_text.map(lambda s: json.dumps({"criterion": s}).encode())),
    st.tuples(st.just("mission"), long_text.map(lambda s: json.dumps({"command": s}).encode())),
    st.tuples(st.sampled_from(("config", "mission")), long_text.map(lambda s: json.dumps({s: 1}).encode())),
    st.tuples(st.just("mission"), st.integers(10**60, 10**4000).map(
        lambda n: ('{"command": "resume", "vehicle": %d}' % n).encode())),
    # unicode: text that names nothing, escapes of lone surrogates and NUL, as value and as name
    st.tuples(st.just("config"), foreign_text.map(lambda s: json.dumps({"criterion": s}).encode())),
    st.tuples(st.just("mission"), foreign_text.filter(lambda s: s not in COMMANDS).map(
        lambda s: json.dumps({"command": s}, ensure_ascii=False).encode())),
    st.tuples(st.sampled_from(("config", "mission")), st.sampled_from(
        (b'{"criterion": "\\ud800"}', b'{"command": "stop\\u0000"}', b'{"\\udfff": 1}', '{"é": 1}'.encode(),
         '{"command": "\u202estop"}'.encode()))),
    # thousands of keys (under 64 KiB)
    st.tuples(st.sampled_from(("config", "mission")), st.integers(1_000, 5_000).map(
        lambda n: json.dumps({f"k{i}": 0 for i in range(n)}).encode())),
    # not JSON at all: bytes, a BOM, two documents, blank
    st.tuples(st.sampled_from(("config", "mission")), st.binary(min_size=1, max_size=300).filter(
        lambda b: b.strip() not in (b"", b"{}") and not b.strip().startswith(b"{"))),
    st.tuples(st.sampled_from(("config", "mission")), st.sampled_from(
        (b"\xef\xbb\xbf{}", b'{"command": "stop"} {"command": "stop"}', b" ", b"\n", b"\x00", b"null", b"[]"))),
    # a payload on a read: whatever it is, refused
    st.tuples(st.sampled_from(("state", "health")), st.binary(min_size=1, max_size=200)),
    # larger than 64 KiB: refused unread
    st.tuples(st.sampled_from(("config", "mission", "health")), st.integers(MAX_PAYLOAD - 10, 2 * MAX_PAYLOAD).map(
        lambda n: b'{"command": "stop", "pad": "' + b"x" * n + b'"}')),
)

#: a get's selector parameters a queryable does not read: refused as a get (Zenoh's own, ``_``-prefixed, aside)
odd_parameters = st.one_of(
    st.sampled_from(("command=stop", "=1", "Vehicle=1", "x=" + "y" * 3000, "\u00e9=1", "candidates=90;_x=1")),
    st.text(st.characters(codec="ascii", categories=("Ll", "Nd")), min_size=1, max_size=12).map(lambda k: f"{k}=1"),
)


def _reply(session: zenoh.Session, key: str, payload: bytes | None = None, attachment: bytes | None = None):
    """The one reply of a get: (ok, JSON body); AssertionError unless there is exactly one."""
    got = list(session.get(key, payload=payload, attachment=attachment, timeout=10.0))
    assert len(got) == 1, (key, len(got))
    r = got[0]
    return r.ok is not None, json.loads((r.ok or r.err).payload.to_bytes())


def _refusal(body: dict) -> str:
    assert set(body) == {"ok", "error"} and body["ok"] is False, body
    error = body["error"]
    assert isinstance(error, str) and error and "\n" not in error and "\r" not in error, error
    assert len(error) <= MAX_ERROR, (len(error), error[:200])
    return error


def _settings(n: int):
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck))


@contextlib.contextmanager
def served(tmp_path, names: tuple[str, ...] = ("state",)) -> Iterator[tuple[Service, zenoh.Session]]:
    """A Service for vehicle 1 (no autostart) on a real Zenoh pair, and the client's session,
    once the client reaches the queryables ``names``."""
    pair = open_zenoh_pair()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    try:
        with Service(config, session=pair.a) as svc:
            wait_service_reachable(pair.b, names=names)
            yield svc, pair.b
    finally:
        pair.b.close()
        pair.a.close()


def test_hostile_requests_are_one_short_counted_refusal_each_and_change_nothing(tmp_path, nightly):
    """Every generated hostile request to config, mission, state or health (with a random
    binary attachment, which the service does not read): one reply, a one-line refusal of at
    most MAX_ERROR characters, one count under rejected.<queryable>, nothing changed or
    journaled; odd selector parameters likewise, counted as rejected.get. After them a
    valid change and a valid command are taken, and diagnostics stays small."""
    with served(tmp_path, names=("state", "config", "health", "mission")) as (svc, client):
        core = svc.core
        config, events = core.config, core.journal.appended

        def unchanged() -> bool:
            return core.config == config and core.mission == "idle" and core.journal.appended == events

        @_settings(1000 if nightly else 150)
        @given(hostile, st.one_of(st.none(), st.binary(max_size=64)))
        def run(request, attachment):
            name, payload = request
            n = core.counters[f"rejected.{name}"]
            _ok, body = _reply(client, keys.service_queryable("robustloc", name), payload, attachment)
            _refusal(body)
            # the worker counts before it answers; a refusal at the door is counted by it just after
            assert wait_until(lambda: core.counters[f"rejected.{name}"] == n + 1, 5), (name, payload[:80])
            assert unchanged()

        run()

        @_settings(200 if nightly else 40)
        @given(st.sampled_from(("service/config", "service/mission", "service/state", "service/health",
                                "estimate", "plan", "diagnostics")), odd_parameters)
        def selectors(key, parameters):
            n = core.counters["rejected.get"]
            ok, body = _reply(client, f"robustloc/{key}?{parameters}")
            assert not ok and "selector parameter" in _refusal(body), (key, parameters, body)
            assert wait_until(lambda: core.counters["rejected.get"] == n + 1, 5), (key, parameters)
            assert unchanged()

        selectors()
        # diagnostics: its 50 newest reasons, each kept short, however long the refused values were
        diagnostics = list(client.get(keys.diagnostics("robustloc"), timeout=5.0))
        assert diagnostics and len(diagnostics[0].ok.payload.to_bytes()) < 50 * (MAX_ERROR + 100) + 8192
        health = _reply(client, keys.service_queryable("robustloc", "health"))[1]
        assert health["worker_alive"] is True and health["mission"] == "idle"
        # still takes a valid change and a valid command
        ok, body = _reply(client, keys.service_queryable("robustloc", "config"), b'{"candidates": 45}')
        assert ok and body["ok"] is True and core.config.candidates == 45
        ok, body = _reply(client, keys.service_queryable("robustloc", "mission"), b'{"command": "start"}')
        assert ok and body["mission"]["state"] == "running"


def test_a_refused_bearings_long_value_is_named_short_on_diagnostics_and_health(tmp_path):
    """A bearing refused for a field of 30 000 characters is refused with a reason of at most
    REASON_CHARS characters, on diagnostics and as health's last refusal of the vehicle."""
    with served(tmp_path, names=("health",)) as (svc, client):
        pub = client.declare_publisher(keys.bearing("robustloc", 1))
        assert wait_until(lambda: pub.matching_status.matching, 5)
        body = {"type": "bearing", "schema": 1, "vehicle": 1, "time": 1.0, "azimuth": 0.3, "sigma": 0.1,
                "frame": "w" * 30_000}
        pub.put(json.dumps(body).encode())
        assert wait_until(lambda: svc.core.counters["rejected.bearing"] == 1, 5)
        reason = svc.core.rejections[-1].reason
        assert "frame" in reason and "30002 characters" in reason and len(reason) <= MAX_ERROR, reason[:200]
        health = _reply(client, keys.service_queryable("robustloc", "health"))[1]
        assert health["bearings_refused"]["1"] == {"since_accepted": 1, "last": reason}
        pub.undeclare()


def test_a_flood_of_concurrent_gets_gets_one_reply_each_and_every_refusal_is_counted(tmp_path):
    """600 gets at once (refused changes, mission status reads, oversized writes, a payload on
    health) while the worker is busy: each gets exactly one reply, the worker's, or at once
    its lane's "ask again" once MAX_REQUESTS - URGENT_RESERVE wait; the refusals counted are
    exactly those replied; a pause sent into the flood is taken (the lane keeps room for it);
    nothing else changes."""
    with served(tmp_path, names=("state", "config", "health", "mission")) as (svc, client):
        core = svc.core
        assert _reply(client, keys.service_queryable("robustloc", "mission"), b'{"command": "start"}')[1]["ok"]
        config, events, c0 = core.config, core.journal.appended, dict(core.counters)
        kinds = [("config", b'{"candidates": -1}'), ("mission", b""), ("mission", b'{"command": "bogus"}'),
                 ("config", b'{"x": "' + b"y" * MAX_PAYLOAD + b'"}'), ("health", b"{}")]
        handlers = []
        with worker_held(svc):   # the worker inside a long update while the flood arrives
            for i in range(600):
                name, payload = kinds[i % len(kinds)]
                handlers.append((name, client.get(keys.service_queryable("robustloc", name),
                                                  payload=payload or None, timeout=10.0)))
            pause = client.get(keys.service_queryable("robustloc", "mission"), payload=b'{"command": "pause"}',
                               timeout=10.0)
            # the lane fills while the worker is held: the rest are answered at once with "ask again"
            assert wait_until(lambda: len(svc.requests) >= MAX_REQUESTS - URGENT_RESERVE, 5)
        replies = [(name, list(h)) for name, h in handlers]
        assert all(len(r) == 1 for _n, r in replies), [len(r) for _n, r in replies]
        refused = {"config": 0, "mission": 0, "health": 0}
        again = 0
        for name, (r,) in replies:
            body = json.loads((r.ok or r.err).payload.to_bytes())
            if body.get("ok") is True:
                assert name == "mission" and body["mission"]["state"] == "running", body
                continue
            error = _refusal(body)
            refused[name] += 1
            again += "ask again" in error
        assert again > 0   # the lane was full: some were refused at once, not queued without bound
        (p,) = list(pause)
        assert json.loads(p.ok.payload.to_bytes())["mission"]["state"] == "paused"
        assert wait_until(lambda: all(core.counters[f"rejected.{n}"] - c0.get(f"rejected.{n}", 0) == k
                                      for n, k in refused.items()), 5), (refused, dict(core.counters))
        assert core.config == config and core.mission == "paused"
        assert core.journal.appended == events + 1   # the pause, and nothing else


def test_a_put_on_a_queryables_key_does_nothing_and_is_a_counted_refusal(tmp_path):
    """A client that puts its request (``session.put("robustloc/service/mission", ...)``)
    instead of getting with a payload: nothing is done (the mission stays, nothing is
    journaled), and each put or delete is one refusal, ``rejected.put``, naming the key, so
    the mistake shows on diagnostics instead of passing in silence."""
    with served(tmp_path, names=("mission",)) as (svc, client):
        core = svc.core
        assert _reply(client, keys.service_queryable("robustloc", "mission"), b'{"command": "start"}')[1]["ok"]
        config, events = core.config, core.journal.appended
        pub = client.declare_publisher(keys.service_queryable("robustloc", "mission"))
        assert wait_until(lambda: pub.matching_status.matching, 5)
        pub.put(b'{"command": "stop"}')
        client.put(keys.service_queryable("robustloc", "config"), b'{"candidates": 90}')
        client.put("robustloc/service/mission/x" + "y" * 5000, b"")
        client.delete(keys.service_queryable("robustloc", "state"))
        assert wait_until(lambda: core.counters["rejected.put"] == 4, 5), dict(core.counters)
        reasons = [r.reason for r in core.rejections if r.key == "put"]
        assert any("a put on 'robustloc/service/mission' does nothing" in r for r in reasons), reasons
        assert any("a delete on 'robustloc/service/state'" in r for r in reasons), reasons
        assert all(len(r) <= MAX_ERROR and "\n" not in r for r in reasons)
        assert core.mission == "running" and core.config == config and core.journal.appended == events
        pub.undeclare()


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


# not strict: RSS is the process's, and heap another test of the worker freed may take the samples
def test_oversized_bearings_while_the_worker_is_busy_hold_bounded_memory(tmp_path):
    """600 bearings of 1 MB each, refused for their size, published while the worker is held
    in a long step: the service holds no more than a bound of their bytes (each is refused
    unread), not every one of them until the worker is back."""
    with served(tmp_path) as (svc, client):
        pub = client.declare_publisher(keys.bearing("robustloc", 1), congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status.matching, 5)
        body = b"x" * (1 << 20)
        with worker_held(svc):
            before = _rss_mb()
            for _ in range(600):
                pub.put(body)
            # every sample has reached the service's session: a get sent after them on the same
            # link is taken by its receiving thread after them
            assert list(client.get(keys.service_queryable("robustloc", "health"), timeout=10.0))
            held = _rss_mb() - before
        assert wait_until(lambda: svc.core.counters["rejected.bearing"] == 600, 30)
        pub.undeclare()
        assert held < 200, f"{held:.0f} MB held for 600 MB of refused bearings"


def test_bearings_from_ever_new_publishers_keep_a_bounded_record_of_their_sources(tmp_path):
    """Each bearing publisher's Zenoh id is remembered (the sample-miss listener names a
    source, not a vehicle), but a peer can make new ids without end: the service keeps the
    BEARING_SOURCES latest, the newest among them, and every bearing is still counted."""
    from robustloc.service.daemon import BEARING_SOURCES

    with served(tmp_path) as (svc, client):
        n = BEARING_SOURCES + 500
        last = None
        for _ in range(n):
            pub = client.declare_publisher(keys.bearing("robustloc", 1))
            pub.put(b"not json", source_info=zenoh.SourceInfo(pub.id, 1))
            last = str(pub.id)
            pub.undeclare()
        assert wait_until(lambda: svc.core.counters["rejected.bearing"] == n, 30), svc.core.counters
        assert len(svc._bearing_sources) == BEARING_SOURCES
        assert svc._bearing_sources[last] == 1


def test_a_flood_of_bearings_ahead_of_the_telemetry_waits_bounded_and_costs_linear_time(tmp_path, zenoh_session):
    """20 000 bearings stamped just ahead of the vehicle's telemetry, each its own (seq): at
    most MAX_HELD wait for it, the rest are refused at once (``bearing.held_full``), so the
    worker's CPU grows with the flood, not with its square (each bearing was checked against
    every one waiting: 8 000 took 8.6 s of CPU, 2026-12-18); what waited is judged as before."""
    import time as _time

    from robustloc.bridges.messages import Bearing
    from robustloc.service.intake import MAX_HELD
    from test_fuzz_service import Rig

    rig = Rig(tmp_path, zenoh_session)
    try:
        core, n = rig.core, 20_000
        refused = core.counters["rejected.bearing"]
        cpu = _time.process_time()
        for i in range(n):
            b = Bearing(vehicle=1, time=rig.t + 0.05, azimuth=1.0, frame="world", sigma=0.1, seq=100 + i)
            core.handle_bearing_payload(1, b.to_bytes(), rig.now)
        cpu = _time.process_time() - cpu
        assert len(core.vehicles[1].held) == MAX_HELD
        assert core.counters["bearing.held_full"] == n - MAX_HELD
        assert core.counters["rejected.bearing"] - refused == n - MAX_HELD
        assert cpu < 0.5 * n / 2_000, f"{cpu:.1f} s of CPU for {n} bearings"   # linear: about 0.07 ms each
        # while they fill the room, even a copy of one that waits is refused (before any scan of them)
        core.handle_bearing_payload(1, Bearing(vehicle=1, time=rig.t + 0.05, azimuth=1.0, frame="world", sigma=0.1,
                                               seq=100).to_bytes(), rig.now)
        assert core.counters["bearing.held_full"] == n - MAX_HELD + 1 and len(core.vehicles[1].held) == MAX_HELD
        rig.now += 5.0   # their wait is over, the telemetry never came: each judged, none kept
        core.tick(rig.now)
        core.flush(rig.now)
        assert core.vehicles[1].held == []
    finally:
        rig.close()


def test_the_services_own_session_drops_a_message_past_its_bound_before_it_is_whole(tmp_path):
    """A Service that opens its own Zenoh session bounds what it reassembles (MAX_MESSAGE,
    Zenoh's ``transport/link/rx/max_message_size``; its default 1 GiB): a request over
    MAX_PAYLOAD and within the bound is answered with its refusal and counted, as before; one
    past the bound is dropped by Zenoh before it is whole (before: reassembled, 200 MB of RSS
    for a 200 MB request, and then refused): no reply, nothing counted, and the service goes
    on. The client's session without shared memory, as a client on another host is (on one
    host Zenoh may hand a large payload over in shared memory, unfragmented)."""
    from conftest import free_port, query_json, zenoh_config

    from robustloc.service.daemon import MAX_MESSAGE

    port = free_port()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False,
                           zenoh_listen=(f"tcp/127.0.0.1:{port}",))
    conf = zenoh_config(connect=(f"tcp/127.0.0.1:{port}",))
    conf.insert_json5("transport/shared_memory/enabled", "false")
    key = keys.service_queryable("robustloc", "config")
    with Service(config) as svc, zenoh.open(conf) as client:
        wait_service_reachable(client, names=("config", "state"))
        within = b"{" + b" " * (MAX_PAYLOAD * 4) + b"}"
        got = [r for r in client.get(key, payload=within, timeout=10.0)]
        assert len(got) == 1 and got[0].ok is not None, got
        assert json.loads(got[0].ok.payload.to_bytes())["ok"] is False
        assert wait_until(lambda: svc.core.counters["rejected.config"] == 1, 5), dict(svc.core.counters)
        past = b"{" + b" " * (MAX_MESSAGE + 1024) + b"}"
        got = [r for r in client.get(key, payload=past, timeout=3.0)]
        assert all(r.ok is None for r in got), [r.ok.payload.to_bytes()[:80] for r in got if r.ok]
        # the service goes on: a read is answered, and the message past the bound was never counted
        reply = query_json(client, keys.service_queryable("robustloc", "state"), timeout=10.0)
        assert reply["counters"].get("rejected.config") == 1, reply["counters"]


def test_a_zenoh_config_file_that_sets_the_message_bound_keeps_its_value(tmp_path):
    """The service's bound applies unless the user's zenoh config file (shared by every
    robustloc process) sets ``transport/link/rx/max_message_size`` itself."""
    from robustloc.bridges.zenoh_session import MAX_MESSAGE_KEY, ZenohSettings, make_config

    plain, own = tmp_path / "plain.json5", tmp_path / "own.json5"
    plain.write_text(json.dumps({"mode": "peer"}))
    own.write_text(json.dumps({"mode": "peer", "transport": {"link": {"rx": {"max_message_size": 5_000_000}}}}))
    bound = 1 << 20
    assert json.loads(make_config(ZenohSettings(), bound).get_json(MAX_MESSAGE_KEY)) == bound
    assert json.loads(make_config(ZenohSettings(config_file=str(plain)), bound).get_json(MAX_MESSAGE_KEY)) == bound
    assert json.loads(make_config(ZenohSettings(config_file=str(own)), bound).get_json(MAX_MESSAGE_KEY)) == 5_000_000
    # every other process's session keeps Zenoh's default (1 GiB)
    assert json.loads(make_config(ZenohSettings()).get_json(MAX_MESSAGE_KEY)) == 1 << 30


def test_a_number_a_float_cannot_hold_is_refused_not_read_as_zero_or_infinity(tmp_path):
    """``{"step": 1e-400}`` asks for a step below a millimetre, which is refused like
    ``4.9e-324``; Python's JSON reads it as 0.0, which for ``step`` means the scenario's step
    (and for ``covariance_budget`` no budget): it must be refused, not taken as 0. The same
    for ``1e400``, named as written. Each: one line, counted, nothing changed or journaled."""
    with served(tmp_path, names=("state", "config")) as (svc, client):
        core, key = svc.core, keys.service_queryable("robustloc", "config")
        ok, body = _reply(client, key, b'{"step": 0.5, "covariance_budget": 0.25}')
        assert ok and body["ok"] is True and core.config.step == 0.5
        config, events = core.config, core.journal.appended
        for text in ("1e-400", "-1E-400", "0.1e-330", "1e400", "-1e400"):
            for name in ("step", "covariance_budget"):
                n = core.counters["rejected.config"]
                ok, body = _reply(client, key, ('{"%s": %s}' % (name, text)).encode())
                error = _refusal(body)
                assert f"number {text!r} is" in error and "float's range" in error, error
                assert wait_until(lambda: core.counters["rejected.config"] == n + 1, 5), (name, text)
                assert core.config == config and core.journal.appended == events, (name, text)
        # the same number written as an integer's digits (JSON has no other kind): a Python
        # int, which float() cannot hold either; refused so, named, not an internal error
        for text in ("1" + "0" * 400, "-" + "9" * 400):
            for name in ("step", "covariance_budget"):
                n = core.counters["rejected.config"]
                ok, body = _reply(client, key, ('{"%s": %s}' % (name, text)).encode())
                error = _refusal(body)
                assert error.startswith(f"{name} ") and "beyond a float's range" in error, error
                assert wait_until(lambda: core.counters["rejected.config"] == n + 1, 5), (name, text)
                assert core.config == config and core.journal.appended == events, (name, text)
        # zero written as zero is zero: the scenario's step, taken
        ok, body = _reply(client, key, b'{"step": 0e-400}')
        assert ok and body["ok"] is True and body["changed"] is True and core.config.step == 0.0
