"""JSON payloads on Zenoh: bearing, estimate, plan, diagnostics (DESIGN §5).

Each message is a frozen dataclass with ``to_bytes()`` / ``from_bytes()``. The wire form
is a UTF-8 JSON object with ``"type"`` (the message name) and ``"schema"`` (an integer
version, currently :data:`SCHEMA_VERSION`). Decoding ignores unknown fields, so a newer
sender can add fields; missing, mistyped or non-finite required fields raise
:class:`MessageError` (a :class:`~robustloc.errors.WireError`) naming the field.

Frames and units follow DESIGN §2: world frame = horizontal plane of MAVLink
``MAV_FRAME_LOCAL_NED`` (x north, y east, metres); angles in radians from +x toward +y,
wrapped to (-pi, pi].
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from robustloc.errors import InputError, WireError, kind_text, number_as_float, refused_text, shown, unique_names

SCHEMA_VERSION = 1

BEARING_FRAMES = ("world", "body")
BEARING_CLOCKS = ("boot", "unix")
MAX_AZIMUTH = 100.0   # rad: |azimuth| accepted before wrapping
MIN_SIGMA = 1e-9      # rad: floor of a claimed precision (the SITL's noise-free floor, sim.sensors)
#: rad: the widest bearing the estimator's Gaussian model can use. Wider, a Gaussian on the
#: circle is nearly uniform yet still "prefers" some directions: bearings uniform within
#: +-150 deg (std 1.51 rad) let noise place an "observable" source among the robot's own
#: positions (1 run of 12; +-180 deg: 4 of 12), none of 48 did at +-100 deg (0.98 rad)
MAX_SIGMA = math.pi / 4


class MessageError(WireError):
    """A JSON payload is not a valid robustloc message."""


def wrap_angle(angle: float) -> float:
    """Wrap an angle (rad) to (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)  # in [-pi, pi]
    return math.pi if wrapped == -math.pi else wrapped


# ---------------------------------------------------------------- field checks


def _fail(kind: str, name: str, why: str) -> MessageError:
    return MessageError(f"{kind}: field {name!r} {why}")


def _kind(value: Any) -> str:
    """A field of the wrong type in JSON's words (:func:`robustloc.errors.kind_text`): "the
    string '1'", "the boolean true", "null", "the list [1]", "the object {'a': 1}"."""
    return kind_text(value, json=True)


def _refused(value: Any, expected: type) -> str:
    """A refused field: the value when of the ``expected`` type, else :func:`_kind`."""
    return refused_text(value, expected, json=True)


def _require(obj: Mapping[str, Any], kind: str, name: str) -> Any:
    if name not in obj or obj[name] is None:
        raise _fail(kind, name, "is missing")
    return obj[name]


def _float(value: Any, kind: str, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(kind, name, f"must be a number, got {_kind(value)}")
    try:
        out = number_as_float(value)
    except InputError:   # an integer of hundreds of digits
        raise _fail(kind, name, f"is beyond a float's range, got {shown(value)}") from None
    if not math.isfinite(out):
        raise _fail(kind, name, f"must be finite, got {shown(value)}")
    return out


def _int(value: Any, kind: str, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise _fail(kind, name, f"must be an integer, got {_kind(value)}")
    return int(value)


def _str(value: Any, kind: str, name: str) -> str:
    if not isinstance(value, str):
        raise _fail(kind, name, f"must be a string, got {_kind(value)}")
    return value


def _bool(value: Any, kind: str, name: str) -> bool:
    if not isinstance(value, bool):
        raise _fail(kind, name, f"must be true or false, got {_kind(value)}")
    return value


def _vector(value: Any, n: int, kind: str, name: str) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != n:
        raise _fail(kind, name, f"must be a list of {n} numbers, got {_kind(value)}")
    return tuple(_float(v, kind, f"{name}[{i}]") for i, v in enumerate(value))


def _matrix2(value: Any, kind: str, name: str) -> tuple[tuple[float, float], tuple[float, float]]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise _fail(kind, name, f"must be a 2x2 list of numbers, got {_kind(value)}")
    rows = tuple(_vector(row, 2, kind, f"{name}[{i}]") for i, row in enumerate(value))
    return rows  # type: ignore[return-value]


def _dumps(obj: dict[str, Any]) -> bytes:
    try:
        return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")
    except ValueError as exc:  # NaN/inf slipped past construction
        raise MessageError(f"{obj.get('type')}: cannot encode non-finite value: {exc}") from exc


def _reject_constant(name: str) -> float:
    raise MessageError(f"non-finite number {name} is not allowed in a message")


#: one decoder made once (json.loads with an option builds a new JSONDecoder on every call);
#: a name given twice is refused, as the service's requests are (which azimuth is meant?)
_DECODE = json.JSONDecoder(parse_constant=_reject_constant, object_pairs_hook=unique_names).decode


def _loads(data: bytes | bytearray | memoryview | str, kind: str) -> dict[str, Any]:
    try:
        text = data if isinstance(data, str) else bytes(data).decode("utf-8")
        obj = _DECODE(text)
    except UnicodeDecodeError as exc:
        raise MessageError(f"{kind}: payload is not UTF-8: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise MessageError(f"{kind}: payload is not JSON: {exc}") from exc
    except InputError as exc:   # a name given twice
        raise MessageError(f"{kind}: payload {exc}") from exc
    except RecursionError as exc:   # nesting deeper than the interpreter's stack: a few KiB of "["
        raise MessageError(f"{kind}: payload is nested too deeply to decode") from exc
    if not isinstance(obj, dict):
        raise MessageError(f"{kind}: payload must be a JSON object, got {_kind(obj)}")
    got_type = obj.get("type")
    if got_type != kind:
        raise MessageError(f"{kind}: payload has type {shown(got_type)}, expected {kind!r}")
    schema = obj.get("schema")
    if isinstance(schema, bool) or not isinstance(schema, int):
        raise MessageError(f"{kind}: field 'schema' must be an integer version, got {_kind(schema)}")
    if schema > SCHEMA_VERSION or schema < 1:
        raise MessageError(f"{kind}: schema version {schema} not supported (this build reads 1..{SCHEMA_VERSION})")
    return obj


class _Message:
    """Shared ``to_bytes`` / ``from_bytes`` plumbing; subclasses define the fields."""

    TYPE: ClassVar[str] = ""

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - overridden
        raise NotImplementedError

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any]):  # pragma: no cover - overridden
        raise NotImplementedError

    def to_bytes(self) -> bytes:
        """UTF-8 JSON with ``type`` and ``schema`` fields."""
        return _dumps({"type": self.TYPE, "schema": SCHEMA_VERSION, **self.to_dict()})

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview | str):
        """Decode ``data``; raises :class:`MessageError` with the offending field."""
        return cls.from_dict(_loads(data, cls.TYPE))


# ---------------------------------------------------------------- Bearing


@dataclass(frozen=True)
class Bearing(_Message):
    """One azimuth measurement of the source from one vehicle.

    vehicle: MAVLink system id. time: s, when the bearing was taken, on ``clock``: "boot"
    (default) = the vehicle's boot clock, the clock of its LOCAL_POSITION_NED.time_boot_ms
    (the SITL's simulated time); "unix" = Unix time (s since 1970, UTC), which the service
    maps to the boot clock through the vehicle's SYSTEM_TIME (time_unix_usec <-> time_boot_ms).
    azimuth: rad, wrapped to (-pi, pi]; from +x (north) toward +y (east) in ``frame``
    ("world": LOCAL_NED plane; "body": relative to the vehicle's heading).
    sigma: standard deviation of the azimuth noise, rad, > 0.
    sensor: producer name ("goniometer", "camera", ...). seq: per-sensor counter.
    """

    TYPE: ClassVar[str] = "bearing"

    vehicle: int
    time: float
    azimuth: float
    frame: str
    sigma: float
    sensor: str = "goniometer"
    seq: int = 0
    clock: str = "boot"

    def __post_init__(self) -> None:
        # a bearing starts every step of the service's loop: a field already of its type
        # (a finite float, an int, a str: what JSON decodes to) is kept as it is, the rest
        # goes through the checks that convert or refuse it
        kind, setattr_ = self.TYPE, object.__setattr__
        if self.clock not in BEARING_CLOCKS:
            raise _fail(kind, "clock", f"must be one of {BEARING_CLOCKS}, got {_refused(self.clock, str)}")
        vehicle = self.vehicle
        if type(vehicle) is not int:
            setattr_(self, "vehicle", vehicle := _int(vehicle, kind, "vehicle"))
        if not 0 <= vehicle <= 255:
            raise _fail(kind, "vehicle", f"must be a MAVLink system id 0..255, got {vehicle}")
        t = self.time
        if type(t) is not float or t - t != 0.0:   # t - t is nan for nan and inf
            setattr_(self, "time", _float(t, kind, "time"))
        azimuth = self.azimuth
        if type(azimuth) is not float or azimuth - azimuth != 0.0:
            azimuth = _float(azimuth, kind, "azimuth")
        if abs(azimuth) > MAX_AZIMUTH:   # a sensor reports a wrapped angle; 1e300 rad is noise
            raise _fail(kind, "azimuth", f"must be within +-{MAX_AZIMUTH:g} rad, got {azimuth:g}")
        setattr_(self, "azimuth", wrap_angle(azimuth))
        if self.frame not in BEARING_FRAMES:
            raise _fail(kind, "frame", f"must be one of {BEARING_FRAMES}, got {_refused(self.frame, str)}")
        sigma = self.sigma
        if type(sigma) is not float or sigma - sigma != 0.0:
            setattr_(self, "sigma", sigma := _float(sigma, kind, "sigma"))
        if not MIN_SIGMA <= sigma <= MAX_SIGMA:
            raise _fail(kind, "sigma", f"must be in [{MIN_SIGMA:g}, pi/4] rad, got {sigma:g}")
        if type(self.sensor) is not str:
            setattr_(self, "sensor", _str(self.sensor, kind, "sensor"))
        seq = self.seq
        if type(seq) is not int:
            setattr_(self, "seq", seq := _int(seq, kind, "seq"))
        if not 0 <= seq < 2**63:
            raise _fail(kind, "seq", f"must be in 0..2**63-1, got {seq}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "vehicle": self.vehicle, "time": self.time, "azimuth": self.azimuth, "frame": self.frame,
            "sigma": self.sigma, "sensor": self.sensor, "seq": self.seq, "clock": self.clock,
        }

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any]) -> "Bearing":
        k = cls.TYPE
        return cls(
            vehicle=_require(obj, k, "vehicle"), time=_require(obj, k, "time"),
            azimuth=_require(obj, k, "azimuth"), frame=_require(obj, k, "frame"),
            sigma=_require(obj, k, "sigma"), sensor=obj.get("sensor", "goniometer"), seq=obj.get("seq", 0),
            clock=obj.get("clock", "boot"),
        )


# ---------------------------------------------------------------- Estimate


@dataclass(frozen=True)
class Estimate(_Message):
    """The service's estimate after one step.

    step: the estimator's update count (1 after the first update). time: s. source: (x, y)
    m, world frame, or None before any estimate exists; while not observable, the provisional
    estimate the planner uses (reason says why). source_cov: 2x2 covariance of the source,
    m^2, or None where none is defined.
    poses: {vehicle: (x m, y m, theta rad)} world frame. criterion / criterion_value: name
    and value of the design criterion at this step (value None if not computed).
    observable: source constrained by the measurements; reason: why not (or "").
    timings: {stage: milliseconds} (``update_ms``, ``plan_ms``, ...). origin: (lat deg, lon
    deg, alt m AMSL) of the world frame's (0, 0), the vehicles' EKF origin (GPS_GLOBAL_ORIGIN),
    or None while none is known.
    """

    TYPE: ClassVar[str] = "estimate"

    step: int
    time: float
    source: tuple[float, float] | None
    source_cov: tuple[tuple[float, float], tuple[float, float]] | None
    poses: Mapping[int, tuple[float, float, float]] = field(default_factory=dict)
    criterion: str = ""
    criterion_value: float | None = None
    observable: bool = True
    reason: str = ""
    timings: Mapping[str, float] = field(default_factory=dict)
    origin: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        k = self.TYPE
        object.__setattr__(self, "step", _int(self.step, k, "step"))
        if self.origin is not None:
            object.__setattr__(self, "origin", _vector(self.origin, 3, k, "origin"))
            if not (-90.0 <= self.origin[0] <= 90.0 and -180.0 <= self.origin[1] <= 180.0):
                raise _fail(k, "origin", f"must be (lat, lon, alt) in degrees and m, got {self.origin}")
        object.__setattr__(self, "time", _float(self.time, k, "time"))
        object.__setattr__(self, "observable", _bool(self.observable, k, "observable"))
        if self.source is not None:
            object.__setattr__(self, "source", _vector(self.source, 2, k, "source"))
        elif self.observable:
            raise _fail(k, "source", "is missing (required when observable is true)")
        if self.source_cov is not None:
            object.__setattr__(self, "source_cov", _matrix2(self.source_cov, k, "source_cov"))
        elif self.observable:
            raise _fail(k, "source_cov", "is missing (required when observable is true)")
        if not isinstance(self.poses, Mapping):
            raise _fail(k, "poses", "must be an object {vehicle: [x, y, theta]}")
        poses: dict[int, tuple[float, ...]] = {}
        for key, pose in self.poses.items():
            try:
                vid = int(key)
            except (TypeError, ValueError) as exc:
                raise _fail(k, "poses", f"has a non-integer vehicle key {shown(key)}") from exc
            x, y, theta = _vector(pose, 3, k, f"poses[{vid}]")
            poses[vid] = (x, y, wrap_angle(theta))
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "criterion", _str(self.criterion, k, "criterion"))
        if self.criterion_value is not None:
            object.__setattr__(self, "criterion_value", _float(self.criterion_value, k, "criterion_value"))
        object.__setattr__(self, "reason", _str(self.reason, k, "reason"))
        if not isinstance(self.timings, Mapping):
            raise _fail(k, "timings", "must be an object {stage: seconds}")
        object.__setattr__(
            self, "timings", {_str(n, k, "timings key"): _float(v, k, f"timings[{n}]") for n, v in self.timings.items()}
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step, "time": self.time,
            "source": None if self.source is None else list(self.source),
            "source_cov": None if self.source_cov is None else [list(r) for r in self.source_cov],
            "poses": {str(v): list(p) for v, p in self.poses.items()},
            "criterion": self.criterion, "criterion_value": self.criterion_value,
            "observable": self.observable, "reason": self.reason, "timings": dict(self.timings),
            "origin": None if self.origin is None else list(self.origin),
        }

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any]) -> "Estimate":
        k = cls.TYPE
        return cls(
            step=_require(obj, k, "step"), time=_require(obj, k, "time"),
            source=obj.get("source"), source_cov=obj.get("source_cov"),
            poses=obj.get("poses") or {}, criterion=obj.get("criterion", ""),
            criterion_value=obj.get("criterion_value"), observable=_require(obj, k, "observable"),
            reason=obj.get("reason", ""), timings=obj.get("timings") or {}, origin=obj.get("origin"),
        )


# ---------------------------------------------------------------- Plan


@dataclass(frozen=True)
class Plan(_Message):
    """The planner's choice for one vehicle at one step.

    heading: rad, world frame, wrapped. target: (north, east, down) m in MAV_FRAME_LOCAL_NED,
    the position sent as SET_POSITION_TARGET_LOCAL_NED. step: the vehicle's step this move
    starts, 0-based. criterion: the criterion that scored the heading (posterior-d for a
    lookahead-d rule), or the fallback's name; score: its value for the chosen heading. time: s. candidates / candidate_scores (optional, only when the
    service is configured to carry them: ``plan_candidates``): headings of the planner's
    grid, rad, world frame, and the criterion's value at each before the guard (null where
    undefined); the chosen heading may lie between them (the planner refines).
    """

    TYPE: ClassVar[str] = "plan"

    vehicle: int
    step: int
    heading: float
    target: tuple[float, float, float]
    criterion: str
    score: float
    time: float = 0.0
    candidates: tuple[float, ...] = ()
    candidate_scores: tuple[float | None, ...] = ()

    def __post_init__(self) -> None:
        k = self.TYPE
        object.__setattr__(self, "vehicle", _int(self.vehicle, k, "vehicle"))
        object.__setattr__(self, "step", _int(self.step, k, "step"))
        c, cs = self.candidates, self.candidate_scores
        if type(c) is not tuple or type(cs) is not tuple or c or cs:   # (the default: nothing to check)
            self._check_candidates()
        object.__setattr__(self, "heading", wrap_angle(_float(self.heading, k, "heading")))
        object.__setattr__(self, "target", _vector(self.target, 3, k, "target"))
        object.__setattr__(self, "criterion", _str(self.criterion, k, "criterion"))
        object.__setattr__(self, "score", _float(self.score, k, "score"))
        object.__setattr__(self, "time", _float(self.time, k, "time"))

    def _check_candidates(self) -> None:
        k = self.TYPE
        for name in ("candidates", "candidate_scores"):
            v = getattr(self, name)
            if isinstance(v, (str, bytes, Mapping)) or not hasattr(v, "__len__"):
                raise _fail(k, name, f"must be a list of numbers, got {_kind(v)}")
        if len(self.candidates) != len(self.candidate_scores):
            raise _fail(k, "candidate_scores", f"has {len(self.candidate_scores)} values for "
                                               f"{len(self.candidates)} candidates")
        object.__setattr__(self, "candidates", tuple(wrap_angle(_float(h, k, f"candidates[{i}]"))
                                                     for i, h in enumerate(self.candidates)))
        object.__setattr__(self, "candidate_scores", tuple(
            None if c is None else _float(c, k, f"candidate_scores[{i}]") for i, c in enumerate(self.candidate_scores)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "vehicle": self.vehicle, "step": self.step, "heading": self.heading, "target": list(self.target),
            "criterion": self.criterion, "score": self.score, "time": self.time,
            **({"candidates": list(self.candidates), "candidate_scores": list(self.candidate_scores)}
               if self.candidates else {}),
        }

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any]) -> "Plan":
        k = cls.TYPE
        return cls(
            vehicle=_require(obj, k, "vehicle"), step=_require(obj, k, "step"),
            heading=_require(obj, k, "heading"), target=_require(obj, k, "target"),
            criterion=_require(obj, k, "criterion"), score=_require(obj, k, "score"),
            time=obj.get("time", 0.0), candidates=obj.get("candidates") or (),
            candidate_scores=obj.get("candidate_scores") or (),
        )


# ---------------------------------------------------------------- Diagnostics


@dataclass(frozen=True)
class Rejection:
    """One rejected input: Zenoh key it came on, reason (short slug), time (s)."""

    key: str
    reason: str
    time: float

    def __post_init__(self) -> None:
        k = "diagnostics.rejection"
        object.__setattr__(self, "key", _str(self.key, k, "key"))
        object.__setattr__(self, "reason", _str(self.reason, k, "reason"))
        object.__setattr__(self, "time", _float(self.time, k, "time"))


@dataclass(frozen=True)
class Diagnostics(_Message):
    """Counters and the most recent rejections of a component.

    counters: {name: count}. last_rejections: newest last. component: who reports
    ("service", "vision-bridge/1", ...). time: s. suppressed: {rejection key: refusals
    counted since the previous message that had no message of their own} (a flood is
    coalesced; the counters are exact).
    """

    TYPE: ClassVar[str] = "diagnostics"

    counters: Mapping[str, int]
    last_rejections: tuple[Rejection, ...] = ()
    component: str = ""
    time: float = 0.0
    suppressed: Mapping[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        k = self.TYPE
        if not isinstance(self.counters, Mapping):
            raise _fail(k, "counters", "must be an object {name: count}")
        object.__setattr__(
            self, "counters", {_str(n, k, "counters key"): _int(v, k, f"counters[{n}]") for n, v in self.counters.items()}
        )
        if isinstance(self.last_rejections, (str, bytes)) or not hasattr(self.last_rejections, "__iter__"):
            raise _fail(k, "last_rejections", "must be a list of {key, reason, time}")
        rejections = []
        for i, item in enumerate(self.last_rejections):
            if isinstance(item, Rejection):
                rejections.append(item)
            elif isinstance(item, Mapping):
                for name in ("key", "reason", "time"):
                    if item.get(name) is None:
                        raise _fail(k, f"last_rejections[{i}].{name}", "is missing")
                rejections.append(Rejection(key=item["key"], reason=item["reason"], time=item["time"]))
            else:
                raise _fail(k, f"last_rejections[{i}]", "must be an object {key, reason, time}")
        object.__setattr__(self, "last_rejections", tuple(rejections))
        object.__setattr__(self, "component", _str(self.component, k, "component"))
        object.__setattr__(self, "time", _float(self.time, k, "time"))
        if not isinstance(self.suppressed, Mapping):
            raise _fail(k, "suppressed", "must be an object {key: count}")
        object.__setattr__(
            self, "suppressed",
            {_str(n, k, "suppressed key"): _int(v, k, f"suppressed[{n}]") for n, v in self.suppressed.items()})

    def to_dict(self) -> dict[str, Any]:
        return {
            "counters": dict(self.counters),
            "last_rejections": [{"key": r.key, "reason": r.reason, "time": r.time} for r in self.last_rejections],
            "component": self.component, "time": self.time, "suppressed": dict(self.suppressed),
        }

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any]) -> "Diagnostics":
        k = cls.TYPE
        return cls(
            counters=_require(obj, k, "counters"), last_rejections=obj.get("last_rejections") or (),
            component=obj.get("component", ""), time=obj.get("time", 0.0), suppressed=obj.get("suppressed") or {},
        )


MESSAGE_TYPES = {cls.TYPE: cls for cls in (Bearing, Estimate, Plan, Diagnostics)}


def decode_message(data: bytes | bytearray | memoryview | str) -> Bearing | Estimate | Plan | Diagnostics:
    """Decode any robustloc JSON message by its ``type`` field."""
    try:
        text = data if isinstance(data, str) else bytes(data).decode("utf-8")
        kind = json.loads(text, parse_constant=_reject_constant).get("type")
    except (UnicodeDecodeError, json.JSONDecodeError, AttributeError, RecursionError) as exc:
        raise MessageError(f"payload is not a JSON object: {exc}") from exc
    if kind not in MESSAGE_TYPES:
        raise MessageError(f"unknown message type {shown(kind)}; expected one of {sorted(MESSAGE_TYPES)}")
    return MESSAGE_TYPES[kind].from_bytes(text)
