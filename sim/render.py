"""Synthetic camera frames for the simulator: the source as a bright disc.

The picture is drawn for a camera model of :mod:`robustloc.bridges.camera` (azimuth
rad, camera frame; continuous px, pixel i centred at i + 0.5): the source is an
anti-aliased disc on a noisy background, with an optional distractor.
:class:`robustloc.sim.sensors.CameraSensor` draws the rover's frames with it, and the
vision bridge's tests and benchmark feed it to the detector.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from robustloc.bridges.camera import CameraModel, Equirectangular360, Pinhole
from robustloc.bridges.messages import wrap_angle
from robustloc.errors import InputError


def _draw_disc(img: np.ndarray, cx: float, cy: float, radius: float, level: float, wrap: bool) -> None:
    """Blend an anti-aliased disc of ``level`` centred at continuous (cx, cy) px into ``img`` (float32)."""
    h, w = img.shape
    r = int(math.ceil(radius + 1.5))
    ys = np.arange(int(math.floor(cy)) - r, int(math.floor(cy)) + r + 1)
    xs = np.arange(int(math.floor(cx)) - r, int(math.floor(cx)) + r + 1)
    ys = ys[(ys >= 0) & (ys < h)]
    if not wrap:
        xs = xs[(xs >= 0) & (xs < w)]
    if ys.size == 0 or xs.size == 0:
        return
    dy = (ys + 0.5 - cy)[:, None]
    dx = (xs + 0.5 - cx)[None, :]
    coverage = np.clip(radius + 0.5 - np.sqrt(dx * dx + dy * dy), 0.0, 1.0).astype(np.float32)
    cols = xs % w if wrap else xs
    patch = img[np.ix_(ys, cols)]
    img[np.ix_(ys, cols)] = patch + coverage * (level - patch)


def render_frame(
    azimuth: float | None,
    camera: CameraModel,
    rng: np.random.Generator,
    *,
    distractor: bool | float = False,
    radius: float = 6.0,
    row: float | None = None,
    source_level: float = 230.0,
    background: float = 40.0,
    noise_sigma: float = 8.0,
    color: bool = False,
) -> np.ndarray:
    """Synthetic camera frame, uint8 (height, width) gray or (height, width, 3) BGR.

    azimuth: rad, camera frame, of the source (None: no source). distractor: True for a
    second equally bright disc at a random azimuth at least 30 deg away, or its azimuth
    (rad). radius: disc radius, px. row: image row of the disc centre (default centre).
    Gaussian pixel noise of ``noise_sigma`` grey levels on a ``background`` level.
    """
    if azimuth is not None and not math.isfinite(azimuth):
        raise InputError(f"azimuth must be finite, got {azimuth!r}")
    if not radius > 0:
        raise InputError(f"radius must be > 0 px, got {radius!r}")
    h, w = camera.height, camera.width
    img = rng.normal(background, noise_sigma, size=(h, w)).astype(np.float32)
    cy = h / 2.0 if row is None else float(row)
    wrap = isinstance(camera, Equirectangular360)
    targets = []
    if azimuth is not None:
        targets.append(azimuth)
    if distractor is not False and distractor is not None:
        if distractor is True:
            base = 0.0 if azimuth is None else azimuth
            span = (math.radians(camera.hfov_deg) / 2.0 * 0.9) if isinstance(camera, Pinhole) else math.pi
            for _ in range(100):
                cand = float(rng.uniform(-span, span))
                if azimuth is None or abs(wrap_angle(cand - base)) > math.radians(30.0) and \
                        (camera.column_of(cand) is not None):
                    break
            targets.append(cand)
        else:
            targets.append(float(distractor))
    for az in targets:
        col = camera.column_of(az)
        if col is not None:
            _draw_disc(img, col, cy, radius, source_level, wrap)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return cv2.cvtColor(out, cv2.COLOR_GRAY2BGR) if color else out
