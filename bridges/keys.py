"""Zenoh key expressions of robustloc, in one place (DESIGN §5).

Every key starts with a configurable ``prefix`` (default ``"robustloc"``); per-vehicle
keys put the MAVLink system id (1..255) second: ``<prefix>/<vehicle>/...``.
Functions validate their arguments and raise :class:`InputError` on a bad prefix or id.
"""

from __future__ import annotations

from robustloc.errors import InputError, shown

DEFAULT_PREFIX = "robustloc"

#: queryable names served by the service under ``<prefix>/service/<name>``
SERVICE_QUERYABLES = ("state", "config", "health", "mission")

_FORBIDDEN = set("*$?#")


def check_prefix(prefix: str) -> str:
    """Return ``prefix`` if it is a concrete Zenoh key (no wildcards, no empty chunk)."""
    if not isinstance(prefix, str) or not prefix:
        raise InputError(f"Zenoh key prefix must be a non-empty string, got {prefix!r}")
    if _FORBIDDEN & set(prefix) or prefix.startswith("/") or prefix.endswith("/") or "//" in prefix:
        raise InputError(f"Zenoh key prefix {prefix!r} must be a concrete key: no wildcards, no empty chunks")
    return prefix


#: the largest system id a vehicle takes: 255 is a ground station's (MAVProxy, QGroundControl,
#: Mission Planner), so serve, sim and the bridges refuse it as a vehicle (keys take it)
MAX_VEHICLE_ID = 254


def check_vehicle_id(vehicle: int, what: str = "vehicle") -> int:
    """Return ``vehicle`` if a vehicle may have it as its MAVLink system id (int,
    1..MAX_VEHICLE_ID); ``what`` names it in the InputError (a flag, a key)."""
    if isinstance(vehicle, bool) or not isinstance(vehicle, int) or not 1 <= vehicle <= MAX_VEHICLE_ID:
        raise InputError(f"{what} must be a vehicle's MAVLink system id in 1..{MAX_VEHICLE_ID} "
                         f"(255 is a ground station's), got {vehicle!r}")
    return vehicle


def check_vehicle(vehicle: int) -> int:
    """Return ``vehicle`` if it is a MAVLink system id (int, 1..255)."""
    if isinstance(vehicle, bool) or not isinstance(vehicle, int) or not 1 <= vehicle <= 255:
        raise InputError(f"vehicle must be a MAVLink system id in 1..255, got {vehicle!r}")
    return vehicle


def parse_vehicle(text: str) -> int:
    """The vehicle a key chunk or a selector parameter names: ``text`` must be a vehicle's
    one spelling in keys, canonical decimal 1..255 (no sign, space or leading zero), so a
    key or selector an access-control rule on ``<prefix>/<vehicle>/...`` does not match
    names no vehicle."""
    if isinstance(text, str) and 1 <= len(text) <= 3 and text.isascii() and text.isdigit() \
            and str(int(text)) == text and 1 <= int(text) <= 255:
        return int(text)
    raise InputError(f"{shown(text, 34)} is not a vehicle id (1..255 in decimal, no sign, space or leading zero)")


def vehicle_root(prefix: str, vehicle: int) -> str:
    """``<prefix>/<vehicle>``."""
    return f"{check_prefix(prefix)}/{check_vehicle(vehicle)}"


def mavlink_in(prefix: str, vehicle: int) -> str:
    """Raw MAVLink frames *to* the vehicle (GCS/service -> vehicle), one frame per sample."""
    return f"{vehicle_root(prefix, vehicle)}/mavlink/in"


def mavlink_out(prefix: str, vehicle: int) -> str:
    """Raw MAVLink frames *from* the vehicle (vehicle -> world), one frame per sample."""
    return f"{vehicle_root(prefix, vehicle)}/mavlink/out"


def bearing(prefix: str, vehicle: int) -> str:
    """JSON :class:`~robustloc.bridges.messages.Bearing` from a sensor of ``vehicle``."""
    return f"{vehicle_root(prefix, vehicle)}/bearing"


def bearing_vehicle(prefix: str, key: str) -> int:
    """The vehicle of a bearing key: ``key`` must be exactly :func:`bearing` of ``prefix``
    and a vehicle spelled as :func:`parse_vehicle` reads it, so a key an access-control rule
    on ``<prefix>/<vehicle>/bearing`` does not match is no vehicle's."""
    try:
        vehicle = parse_vehicle(key[len(prefix) + 1:-len("/bearing")])
    except InputError:
        vehicle = None
    if vehicle is not None and key == bearing(prefix, vehicle):
        return vehicle
    raise InputError(f"bearing on {key[:80]!r}: not a vehicle's bearing key "
                     f"(expected {check_prefix(prefix)}/<vehicle 1..255>/bearing)")


def camera(prefix: str, vehicle: int) -> str:
    """Encoded camera frames (see :func:`robustloc.bridges.frames.encode_frame`)."""
    return f"{vehicle_root(prefix, vehicle)}/camera"


def estimate(prefix: str) -> str:
    """JSON :class:`~robustloc.bridges.messages.Estimate` from the service."""
    return f"{check_prefix(prefix)}/estimate"


def plan(prefix: str) -> str:
    """JSON :class:`~robustloc.bridges.messages.Plan` from the service."""
    return f"{check_prefix(prefix)}/plan"


def diagnostics(prefix: str) -> str:
    """JSON :class:`~robustloc.bridges.messages.Diagnostics` (service and bridges)."""
    return f"{check_prefix(prefix)}/diagnostics"


def service_queryable(prefix: str, name: str) -> str:
    """``<prefix>/service/<name>`` for ``name`` in :data:`SERVICE_QUERYABLES`."""
    if name not in SERVICE_QUERYABLES:
        raise InputError(f"unknown service queryable {name!r}; expected one of {SERVICE_QUERYABLES}")
    return f"{check_prefix(prefix)}/service/{name}"


def sim_truth(prefix: str) -> str:
    """Ground truth from the simulator, for evaluation only (the service never reads it)."""
    return f"{check_prefix(prefix)}/sim/truth"


def liveliness_service(prefix: str) -> str:
    """Liveliness token announcing the service."""
    return f"{check_prefix(prefix)}/liveliness/service"


def liveliness_service_instance(prefix: str, zid: str) -> str:
    """Liveliness token announcing one service session (``zid``: its Zenoh id), beside
    :func:`liveliness_service`: a service tells another on its prefix from itself by it."""
    if not isinstance(zid, str) or not zid or _FORBIDDEN & set(zid) or "/" in zid:
        raise InputError(f"a Zenoh id must be one concrete key chunk, got {zid!r}")
    return f"{liveliness_service(prefix)}/{zid}"


def liveliness_vehicle(prefix: str, vehicle: int) -> str:
    """Liveliness token announcing one vehicle."""
    return f"{check_prefix(prefix)}/liveliness/vehicle/{check_vehicle(vehicle)}"
