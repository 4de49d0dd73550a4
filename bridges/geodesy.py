"""Local NED (m) <-> geodetic (degrees) about an origin, flat earth (DESIGN §2).

Good to centimetres within a few kilometres of the origin, the scale of a mission; the
MAVLink EKF origin (GPS_GLOBAL_ORIGIN) is the usual origin.
"""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6378137.0   # WGS-84 equatorial radius
#: ArduPilot SITL's default location (CMAC): lat deg, lon deg, alt m (AMSL)
ARDUPILOT_SITL_HOME = (-35.363261, 149.165230, 584.0)


def is_geodetic_point(lat: float, lon: float, alt: float) -> bool:
    """Whether (lat deg, lon deg, alt m) can be a point on the earth: finite, in range."""
    return math.isfinite(alt) and -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0


def local_to_geodetic(north: float, east: float, origin_lat: float, origin_lon: float) -> tuple[float, float]:
    """(lat, lon) degrees of a LOCAL_NED position (north, east m) about the origin."""
    lat = origin_lat + math.degrees(north / EARTH_RADIUS_M)
    lon = origin_lon + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(origin_lat))))
    return lat, lon


def geodetic_to_local(lat: float, lon: float, origin_lat: float, origin_lon: float) -> tuple[float, float]:
    """(north, east) m about the origin of (lat, lon) degrees: local_to_geodetic's inverse."""
    return (math.radians(lat - origin_lat) * EARTH_RADIUS_M,
            math.radians(lon - origin_lon) * EARTH_RADIUS_M * math.cos(math.radians(origin_lat)))
