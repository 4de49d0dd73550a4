"""docs/schemas/: current with the message types, and every JSON payload the service and
the SITL put on Zenoh (and every service reply) validates against its schema."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest
from conftest import wait_until
from test_service import Mission

from robustloc.bridges import keys
from robustloc.bridges.messages import Bearing
from robustloc.errors import RobustlocError
from robustloc.cli import main
from robustloc.schemas import all_schemas, render
from robustloc.service.daemon import Service

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "docs" / "schemas"


def validators() -> dict[str, jsonschema.protocols.Validator]:
    out = {}
    for name in all_schemas():
        schema = json.loads((COMMITTED / name).read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        out[name.removesuffix(".schema.json")] = jsonschema.Draft202012Validator(schema)
    return out


def unnamed_fields(schema: dict, obj: object) -> set[str]:
    """The top-level fields of ``obj`` its schema (the branch of a oneOf it matches) does
    not name, where that branch names its fields: a field the payload carries and the
    shipped schema does not describe."""
    for branch in schema.get("oneOf", [schema]):
        if jsonschema.Draft202012Validator({**branch, "$defs": schema.get("$defs", {})}).is_valid(obj):
            props = branch.get("properties")
            return set() if props is None or not isinstance(obj, dict) else set(obj) - set(props)
    return set()


def test_committed_schemas_are_current(tmp_path):
    assert main(["schemas", "--out", str(tmp_path)]) == 0
    fresh = {p.name: p.read_text() for p in tmp_path.iterdir()}
    committed = {p.name: p.read_text() for p in COMMITTED.glob("*.json")}
    assert fresh == committed, "docs/schemas is stale: run `robustloc schemas --out docs/schemas`"
    assert fresh == {n: render(s) for n, s in all_schemas().items()}


def test_schemas_refuse_what_the_decoders_refuse():
    v = validators()
    good = {"type": "bearing", "schema": 1, "vehicle": 1, "time": 1.0, "azimuth": 0.5, "frame": "world",
            "sigma": 0.1}
    assert v["bearing"].is_valid(good)
    for bad in ({"frame": "north"}, {"sigma": 0.0}, {"sigma": 1.0}, {"vehicle": 256}, {"time": "now"},
                {"type": "plan"}):
        assert not v["bearing"].is_valid({**good, **bad}), bad
        with pytest.raises(RobustlocError):   # the decoder refuses it too
            Bearing.from_bytes(json.dumps({**good, **bad}).encode())
    no_time = dict(good)
    del no_time["time"]
    assert not v["bearing"].is_valid(no_time)
    est = {"type": "estimate", "schema": 1, "step": 0, "time": 0.0, "source": [0, 1],
           "source_cov": [[1, 0], [0, 1]], "observable": True, "poses": {"1": [0, 0, 0]}}
    assert v["estimate"].is_valid(est)
    assert not v["estimate"].is_valid({**est, "source_cov": [[1, 0]]})
    assert not v["estimate"].is_valid({**est, "poses": {"one": [0, 0, 0]}})


def test_request_schemas_refuse_the_requests_the_service_refuses_for_their_shape(tmp_path):
    """What the request schemas refuse (a name not run-time, a wrong type, no key, a command
    not known, a vehicle beside another command than resume) the service refuses too; what
    they accept of these shapes it takes."""
    from robustloc.service.core import ServiceCore
    from robustloc.service.config import ServiceConfig
    from robustloc.service.journal import Journal
    from test_fuzz_service import FakeOutputs

    v = validators()
    config = ServiceConfig(vehicles=(1,), journal=str(tmp_path / "j.db"), autostart=False)
    with Journal(config.journal) as journal:
        core = ServiceCore(config, journal, FakeOutputs())
        for name, schema, body in (
                ("config", "service-config-request", {}), ("config", "service-config-request", {"lag": 3}),
                ("config", "service-config-request", {"candidates": "90"}),
                ("config", "service-config-request", {"refine": 1}),
                ("config", "service-config-request", {"criterion": None}),
                ("mission", "service-mission-request", {}),
                ("mission", "service-mission-request", {"command": "fly"}),
                ("mission", "service-mission-request", {"command": "stop", "vehicle": 1}),
                ("mission", "service-mission-request", {"command": "resume", "vehicle": True}),
                ("mission", "service-mission-request", {"command": "status", "force": True})):
            assert not v[schema].is_valid(body), body
            assert core.request(name, json.dumps(body).encode())["ok"] is False, body
        for name, schema, body in (
                ("config", "service-config-request", {"candidates": 90, "criterion": "lookahead-d"}),
                ("config", "service-config-request", {"step": 1}),
                ("mission", "service-mission-request", {"command": "start"}),
                ("mission", "service-mission-request", {"command": "resume", "vehicle": 1}),
                ("mission", "service-mission-request", {"command": "stop", "vehicle": None})):
            assert v[schema].is_valid(body), body
            assert core.request(name, json.dumps(body).encode())["ok"] is True, body


def test_every_payload_of_a_mission_validates(tmp_path):
    v = validators()
    m = Mission(tmp_path, steps=4)
    seen: list[tuple[str, bytes]] = []
    client = m.pair.b
    sub = client.declare_subscriber("robustloc/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(m.estimates) >= 4, 5)
            # a refused bearing makes the service publish diagnostics
            client.put(keys.bearing("robustloc", 1), b"not json")
            assert wait_until(lambda: any(k == keys.diagnostics("robustloc") for k, _ in seen), 10)
            replies = [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in client.get("robustloc/**", timeout=5)
                       if r.ok]
            requests = [("service-config-request", b'{"candidates": 90}'),
                        ("service-mission-request", b'{"command": "status"}')]
            for key, payload in ((keys.service_queryable("robustloc", "config"), b'{"candidates": 90}'),
                                 (keys.service_queryable("robustloc", "config"), b'{"candidates": -1}'),
                                 (keys.service_queryable("robustloc", "mission"), b'{"command": "status"}'),
                                 (keys.service_queryable("robustloc", "mission"), b'{"command": "fly"}')):
                replies += [(key, r.ok.payload.to_bytes()) for r in client.get(key, payload=payload, timeout=5)]
        m.stop_sims()
    finally:
        sub.undeclare()
        m.close()
    schema_of = {keys.estimate("robustloc"): "estimate", keys.plan("robustloc"): "plan",
                 keys.diagnostics("robustloc"): "diagnostics", keys.sim_truth("robustloc"): "truth",
                 keys.bearing("robustloc", 1): "bearing",
                 **{keys.service_queryable("robustloc", n): f"service-{n}" for n in keys.SERVICE_QUERYABLES}}
    checked: dict[str, int] = {}
    for name, payload in requests:   # what the client sent, which the service took
        assert not list(v[name].iter_errors(json.loads(payload))), (name, payload)
        checked[name] = checked.get(name, 0) + 1
    for key, payload in seen + replies:
        if key not in schema_of or payload == b"not json":
            continue   # raw MAVLink frames, the refused bearing
        name = schema_of[key]
        obj = json.loads(payload)
        errors = [e.message for e in v[name].iter_errors(obj)]
        assert not errors, (key, errors, payload[:300])
        assert not unnamed_fields(v[name].schema, obj), (key, unnamed_fields(v[name].schema, obj))
        checked[name] = checked.get(name, 0) + 1
    assert set(checked) == set(v), checked   # every schema met at least one real payload
    assert checked["estimate"] >= 4 and checked["bearing"] >= 5 and checked["truth"] >= 5
