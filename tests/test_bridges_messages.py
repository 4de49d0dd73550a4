"""JSON messages and Zenoh keys of robustloc.bridges."""

from __future__ import annotations

import json
import math

import pytest

from robustloc.bridges import keys
from robustloc.bridges.messages import (
    SCHEMA_VERSION, Bearing, Diagnostics, Estimate, MessageError, Plan, Rejection, decode_message, wrap_angle,
)
from robustloc.errors import InputError, WireError

SAMPLES = [
    Bearing(vehicle=1, time=12.5, azimuth=0.75, frame="world", sigma=0.1, sensor="goniometer", seq=7),
    Bearing(vehicle=2, time=0.0, azimuth=-3.0, frame="body", sigma=1e-3, sensor="camera"),
    Estimate(step=3, time=4.0, source=(0.1, 0.95), source_cov=((0.01, 0.002), (0.002, 0.03)),
             poses={1: (0.0, 0.01, 1.2), 2: (1.0, -2.0, -0.5)}, criterion="posterior-D", criterion_value=0.0123,
             observable=True, reason="", timings={"update": 0.002, "plan": 0.01}),
    Estimate(step=0, time=0.0, source=None, source_cov=None, observable=False, reason="one bearing only"),
    Plan(vehicle=1, step=4, heading=1.5, target=(0.02, 0.03, 0.0), criterion="uncertainty-D", score=-2.5, time=3.0),
    Diagnostics(counters={"bearings": 10, "no_blob": 2},
                last_rejections=(Rejection("robustloc/1/camera", "no_blob", 1.5),), component="vision-bridge/1",
                time=9.0, suppressed={"bearing": 41}),
    Diagnostics(counters={}),
    Plan(vehicle=2, step=5, heading=-0.5, target=(0.0, 0.01, 0.0), criterion="posterior-d", score=0.5,
         candidates=(-2.0, 0.0, 2.0), candidate_scores=(0.7, None, 0.5)),
]


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(message):
    data = message.to_bytes()
    obj = json.loads(data.decode("utf-8"))
    assert obj["schema"] == SCHEMA_VERSION and obj["type"] == message.TYPE
    again = type(message).from_bytes(data)
    assert again == message
    assert decode_message(data) == message


@pytest.mark.parametrize("message", SAMPLES, ids=lambda m: type(m).__name__)
def test_unknown_fields_are_ignored(message):
    obj = json.loads(message.to_bytes())
    obj["added_in_a_later_version"] = {"x": [1, 2]}
    assert type(message).from_bytes(json.dumps(obj).encode()) == message


def test_bearing_azimuth_is_wrapped():
    b = Bearing(vehicle=1, time=0.0, azimuth=3 * math.pi / 2, frame="world", sigma=0.1)
    assert b.azimuth == pytest.approx(-math.pi / 2)
    assert wrap_angle(-math.pi) == math.pi
    assert Bearing.from_bytes(b.to_bytes()).azimuth == pytest.approx(-math.pi / 2)


def _bearing_dict(**changes):
    obj = json.loads(SAMPLES[0].to_bytes())
    obj.update(changes)
    return obj


@pytest.mark.parametrize("field", ["vehicle", "time", "azimuth", "frame", "sigma"])
def test_missing_required_field_is_named(field):
    obj = _bearing_dict()
    del obj[field]
    with pytest.raises(MessageError, match=field):
        Bearing.from_bytes(json.dumps(obj).encode())


@pytest.mark.parametrize("raw, field", [
    (b'{"type":"bearing","schema":1,"vehicle":1,"time":NaN,"azimuth":0,"frame":"world","sigma":0.1}', "NaN"),
    (b'{"type":"bearing","schema":1,"vehicle":1,"time":0,"azimuth":Infinity,"frame":"world","sigma":0.1}', "Infinity"),
    (json.dumps(_bearing_dict(sigma=-0.1)).encode(), "sigma"),
    (json.dumps(_bearing_dict(frame="ned")).encode(), "frame"),
    (json.dumps(_bearing_dict(time="soon")).encode(), "time"),
    (json.dumps(_bearing_dict(vehicle=True)).encode(), "vehicle"),
])
def test_bad_values_rejected(raw, field):
    with pytest.raises(MessageError, match=field):
        Bearing.from_bytes(raw)


@pytest.mark.parametrize("changes, says", [
    ({"time": "1.5"}, "field 'time' must be a number, got the string '1.5'"),
    ({"azimuth": True}, "field 'azimuth' must be a number, got the boolean true"),
    ({"sigma": [0.1]}, "field 'sigma' must be a number, got the list [0.1]"),
    ({"sigma": {"deg": 5}}, "field 'sigma' must be a number, got the object {'deg': 5}"),
    ({"vehicle": "1"}, "field 'vehicle' must be an integer, got the string '1'"),
    ({"vehicle": 1.5}, "field 'vehicle' must be an integer, got the number 1.5"),
    ({"seq": [1]}, "field 'seq' must be an integer, got the list [1]"),
    ({"sensor": 3}, "field 'sensor' must be a string, got the number 3"),
    ({"sensor": None}, "field 'sensor' must be a string, got null"),
    ({"frame": 1}, "field 'frame' must be one of ('world', 'body'), got the number 1"),
    ({"frame": "ned"}, "field 'frame' must be one of ('world', 'body'), got 'ned'"),
    ({"clock": False}, "field 'clock' must be one of ('boot', 'unix'), got the boolean false"),
    ({"schema": "1"}, "field 'schema' must be an integer version, got the string '1'"),
])
def test_a_field_of_the_wrong_type_is_named_in_jsons_words_as_the_loaders_name_theirs(changes, says):
    """The words of robustloc.errors.kind_text (a JSON object is "the object", not TOML's
    "the table"), still a MessageError naming the field."""
    with pytest.raises(MessageError) as refused:
        Bearing.from_bytes(json.dumps(_bearing_dict(**changes)).encode())
    assert str(refused.value) == f"bearing: {says}"


@pytest.mark.parametrize("raw, says", [
    (b"[1, 2]", "bearing: payload must be a JSON object, got the list [1, 2]"),
    (b'"x"', "bearing: payload must be a JSON object, got the string 'x'"),
    (b"null", "bearing: payload must be a JSON object, got null"),
])
def test_a_payload_of_the_wrong_type_is_named_in_jsons_words(raw, says):
    with pytest.raises(MessageError) as refused:
        Bearing.from_bytes(raw)
    assert str(refused.value) == says


def test_the_other_messages_vectors_and_matrices_say_the_same():
    obj = json.loads(SAMPLES[2].to_bytes())
    for name, value, says in (("source", "0, 1", "field 'source' must be a list of 2 numbers, got the string '0, 1'"),
                              ("source", [0.1, "1"], "field 'source[1]' must be a number, got the string '1'"),
                              ("source_cov", 7, "field 'source_cov' must be a 2x2 list of numbers, got the number 7")):
        with pytest.raises(MessageError) as refused:
            Estimate.from_bytes(json.dumps(obj | {name: value}).encode())
        assert str(refused.value) == f"estimate: {says}"


@pytest.mark.parametrize("raw, why", [
    (b"\xff\xfe", "UTF-8"),
    (b"{not json", "JSON"),
    (b"[1, 2]", "object"),
    (json.dumps(_bearing_dict(type="plan")).encode(), "type"),
    (json.dumps(_bearing_dict(schema=SCHEMA_VERSION + 1)).encode(), "schema"),
    (json.dumps({k: v for k, v in _bearing_dict().items() if k != "schema"}).encode(), "schema"),
])
def test_bad_payloads_rejected(raw, why):
    with pytest.raises(WireError, match=why):
        Bearing.from_bytes(raw)


def test_non_finite_rejected_at_construction():
    with pytest.raises(MessageError, match="time"):
        Bearing(vehicle=1, time=float("nan"), azimuth=0.0, frame="world", sigma=0.1)
    with pytest.raises(MessageError, match=r"source\[1\]"):
        Estimate(step=1, time=0.0, source=(0.0, float("inf")), source_cov=((1, 0), (0, 1)))
    with pytest.raises(MessageError, match=r"target\[2\]"):
        Plan(vehicle=1, step=1, heading=0.0, target=(0.0, 0.0, float("nan")), criterion="D", score=1.0)
    with pytest.raises(MessageError, match=r"candidate_scores\[1\]"):
        Plan(vehicle=1, step=1, heading=0.0, target=(0.0, 0.0, 0.0), criterion="D", score=1.0,
             candidates=(0.0, 1.0), candidate_scores=(1.0, float("inf")))
    with pytest.raises(MessageError, match="2 values for 1 candidates"):
        Plan(vehicle=1, step=1, heading=0.0, target=(0.0, 0.0, 0.0), criterion="D", score=1.0,
             candidates=(0.0,), candidate_scores=(1.0, 2.0))
    # without candidates the wire is the one older readers know
    assert "candidates" not in json.loads(SAMPLES[4].to_bytes())
    with pytest.raises(MessageError, match="source_cov"):
        Estimate(step=1, time=0.0, source=(0.0, 1.0), source_cov=None, observable=True)
    with pytest.raises(MessageError, match="counters"):
        Diagnostics(counters={"x": 1.5})


def test_an_integer_no_float_holds_is_a_message_error_in_every_float_field():
    """JSON has one kind of number: 10**400 written out in digits decodes as a Python int,
    which float() cannot hold (OverflowError). Each float field refuses it as a MessageError
    naming the field, as it refuses 1e400 (read as inf), not with an OverflowError."""
    digits = "1" + "0" * 400
    bearing = json.loads(Bearing(vehicle=1, time=1.5, azimuth=0.5, frame="world", sigma=0.1).to_bytes())
    for name in ("time", "azimuth", "sigma"):
        text = json.dumps({**bearing, name: 0}).replace(f'"{name}": 0', f'"{name}": -{digits}')
        with pytest.raises(MessageError, match=f"field '{name}' is beyond a float's range"):
            Bearing.from_bytes(text.encode())
    with pytest.raises(MessageError, match=r"field 'source\[0\]' is beyond a float's range"):
        Estimate(step=1, time=0.0, source=(int(digits), 0.0), source_cov=((1, 0), (0, 1)))


def test_estimate_missing_observable_and_bad_pose():
    obj = json.loads(SAMPLES[2].to_bytes())
    del obj["observable"]
    with pytest.raises(MessageError, match="observable"):
        Estimate.from_bytes(json.dumps(obj))
    obj = json.loads(SAMPLES[2].to_bytes())
    obj["poses"]["1"] = [0.0, 1.0]
    with pytest.raises(MessageError, match=r"poses\[1\]"):
        Estimate.from_bytes(json.dumps(obj))


@pytest.mark.parametrize("key, vehicle", [("robustloc/1/bearing", 1), ("robustloc/255/bearing", 255),
                                           ("fleet/a/7/bearing", 7)])
def test_a_canonical_bearing_key_names_its_vehicle(key, vehicle):
    assert keys.bearing_vehicle(key.rsplit("/", 2)[0], key) == vehicle


@pytest.mark.parametrize("key", ["robustloc/01/bearing", "robustloc/+1/bearing", "robustloc/ 1/bearing",
                                 "robustloc/1.0/bearing", "robustloc/0/bearing", "robustloc/256/bearing",
                                 "robustloc/\u0661/bearing", "robustloc/1/2/bearing", "x/robustloc/1/bearing",
                                 "robustloc/1/bearing/x", "robustloc/bearing", "robustlocX1/bearing"])
def test_any_other_bearing_key_is_no_vehicles(key):
    with pytest.raises(InputError, match="not a vehicle's bearing key"):
        keys.bearing_vehicle("robustloc", key)


@pytest.mark.parametrize("text", ["01", "+1", " 1", "1 ", "1.0", "0", "256", "1000", "\u0661", "", "1;2", "0x1"])
def test_a_vehicle_id_has_one_spelling_in_keys_and_selectors(text):
    """The one rule the bearing keys and ``plan?vehicle=N`` read a vehicle id by."""
    assert [keys.parse_vehicle(t) for t in ("1", "9", "42", "255")] == [1, 9, 42, 255]
    with pytest.raises(InputError, match="is not a vehicle id"):
        keys.parse_vehicle(text)


def test_decode_message_unknown_type():
    with pytest.raises(MessageError, match="unknown message type"):
        decode_message(b'{"type":"weather","schema":1}')


def test_keys():
    assert keys.mavlink_in("robustloc", 1) == "robustloc/1/mavlink/in"
    assert keys.mavlink_out("fleet/a", 7) == "fleet/a/7/mavlink/out"
    assert keys.bearing("robustloc", 2) == "robustloc/2/bearing"
    assert keys.camera("robustloc", 2) == "robustloc/2/camera"
    assert keys.estimate("p") == "p/estimate" and keys.plan("p") == "p/plan" and keys.diagnostics("p") == "p/diagnostics"
    assert keys.service_queryable("p", "state") == "p/service/state"
    assert keys.sim_truth("p") == "p/sim/truth"
    for bad_prefix in ("", "a/*", "a//b", "/a", "a/"):
        with pytest.raises(InputError):
            keys.bearing(bad_prefix, 1)
    for bad_vehicle in (0, 256, True, "1"):
        with pytest.raises(InputError):
            keys.bearing("p", bad_vehicle)
    with pytest.raises(InputError):
        keys.service_queryable("p", "shutdown")


def test_diagnostics_rejection_entries_checked():
    obj = json.loads(SAMPLES[5].to_bytes())
    del obj["last_rejections"][0]["reason"]
    with pytest.raises(MessageError, match=r"last_rejections\[0\].reason"):
        Diagnostics.from_bytes(json.dumps(obj))
    obj["last_rejections"] = ["not an object"]
    with pytest.raises(MessageError, match=r"last_rejections\[0\]"):
        Diagnostics.from_bytes(json.dumps(obj))
    for bad in ([1], {"bearing": 1.5}, {"bearing": "3"}):
        with pytest.raises(MessageError, match=r"suppressed"):
            Diagnostics.from_bytes(json.dumps(dict(json.loads(SAMPLES[5].to_bytes()), suppressed=bad)))
