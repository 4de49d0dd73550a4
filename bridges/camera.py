"""Camera models: pixel column <-> azimuth for the frames the vision bridge reads.

Pixel convention: continuous image coordinate x in [0, width), pixel i covers
[i, i+1) so its centre is i + 0.5. Azimuths are in the camera frame, rad, positive to
the right of the optical axis (from +x toward +y when the camera looks along +x, as
DESIGN §2), wrapped to (-pi, pi].

- :class:`Equirectangular360`: a 360 deg strip; x = width/2 is azimuth 0, x = 0 is -pi.
- :class:`Pinhole`: horizontal field of view ``hfov_deg``; ``x - cx = fx tan(azimuth)``.

``to_dict()`` gives a model's wire form; the inverse, ``camera_from_dict``, decodes a
frame header and so lives with the frame format in :mod:`robustloc.bridges.frames`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from robustloc.bridges.messages import wrap_angle
from robustloc.errors import InputError


def _check_size(width: int, height: int) -> None:
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or not 8 <= v <= 16384:
            raise InputError(f"camera {name} must be an integer in 8..16384 px, got {v!r}")


@dataclass(frozen=True)
class Equirectangular360:
    """360 deg equirectangular strip: azimuth = 2 pi (x / width - 1/2), rad."""

    width: int = 640
    height: int = 480
    MODEL = "equirectangular"

    def __post_init__(self) -> None:
        _check_size(self.width, self.height)

    def azimuth_of(self, x: float) -> float:
        """Azimuth (rad, camera frame) of continuous column ``x`` (px)."""
        return wrap_angle(2.0 * math.pi * (x / self.width - 0.5))

    def column_of(self, azimuth: float) -> float | None:
        """Continuous column (px) where ``azimuth`` (rad) appears; always visible."""
        return (wrap_angle(azimuth) / (2.0 * math.pi) + 0.5) * self.width % self.width

    def azimuth_per_pixel(self, x: float) -> float:
        """|d azimuth / dx| at column ``x``, rad/px."""
        return 2.0 * math.pi / self.width

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.MODEL, "width": self.width, "height": self.height}


@dataclass(frozen=True)
class Pinhole:
    """Pinhole camera: x - cx = fx tan(azimuth), cx = width/2, fx = cx / tan(hfov/2)."""

    width: int = 640
    height: int = 480
    hfov_deg: float = 90.0
    MODEL = "pinhole"

    def __post_init__(self) -> None:
        _check_size(self.width, self.height)
        if isinstance(self.hfov_deg, bool) or not isinstance(self.hfov_deg, (int, float)) \
                or not 1.0 <= float(self.hfov_deg) <= 170.0:
            raise InputError(f"pinhole hfov_deg must be in [1, 170] deg, got {self.hfov_deg!r}")
        object.__setattr__(self, "hfov_deg", float(self.hfov_deg))

    @property
    def fx(self) -> float:
        """Focal length, px."""
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    def azimuth_of(self, x: float) -> float:
        return math.atan2(x - self.width / 2.0, self.fx)

    def column_of(self, azimuth: float) -> float | None:
        """Column (px) of ``azimuth`` (rad), or None outside the field of view."""
        a = wrap_angle(azimuth)
        if abs(a) >= math.radians(self.hfov_deg) / 2.0:
            return None
        return self.width / 2.0 + self.fx * math.tan(a)

    def azimuth_per_pixel(self, x: float) -> float:
        u = x - self.width / 2.0
        return self.fx / (self.fx * self.fx + u * u)

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.MODEL, "width": self.width, "height": self.height, "hfov_deg": self.hfov_deg}


CameraModel = Equirectangular360 | Pinhole
CAMERA_MODELS = {Equirectangular360.MODEL: Equirectangular360, Pinhole.MODEL: Pinhole}
