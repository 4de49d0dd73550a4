"""Source detection in one camera image: the single bright blob and its azimuth (OpenCV).

Image columns and azimuths follow :mod:`robustloc.bridges.camera` (continuous px,
pixel i centred at i + 0.5; azimuth rad, camera frame). A frame with no blob, with
several blobs, or with a bright region larger than a point source can be (a saturated
or glared frame, whose centroid is no direction at all) gives no azimuth and its
reason, which is also the vision bridge's counter name.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from robustloc.bridges.camera import CameraModel, Equirectangular360

# no-azimuth reasons (Detection.reason; diagnostic counter names)
NO_BLOB = "no_blob"
SEVERAL_BLOBS = "several_blobs"
BLOB_TOO_LARGE = "blob_too_large"
MAX_AREA_FRACTION = 0.01   # of the image: a disc of radius 31 px at 640x480 (the SITL's source: 6 px)


@dataclass(frozen=True)
class Blob:
    """A bright region: intensity-weighted centroid (x, y) in continuous px, area in px."""

    x: float
    y: float
    area: int


@dataclass(frozen=True)
class Detection:
    """Result of :func:`detect_source`: azimuth (rad, camera frame) and its sigma (rad),
    or azimuth None with ``reason`` ("no_blob" / "several_blobs" / "blob_too_large")."""

    azimuth: float | None
    sigma: float | None
    reason: str
    blobs: tuple[Blob, ...] = ()

    @property
    def ok(self) -> bool:
        return self.azimuth is not None


def find_blobs(gray: np.ndarray, *, threshold: int = 128, min_area: int = 4, wrap: bool = False) -> list[Blob]:
    """Bright blobs of a uint8 gray image: threshold + external contours, then an
    intensity-weighted centroid (weights ``gray - threshold/2``) over each contour's box.
    With ``wrap`` (360 deg strip), blobs cut by the left/right edge are merged."""
    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    h, w = gray.shape
    _, mask = cv2.threshold(gray, threshold, 255, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    low = threshold // 2
    raw: list[tuple[float, float, float, int, int, int]] = []  # m00, m10 (abs), m01 (abs), area, x0, x1
    for contour in contours:
        x, y, bw, bh = cv2.boundingRect(contour)
        area = int(cv2.countNonZero(mask[y:y + bh, x:x + bw]))
        if area < min_area:
            continue
        x0, y0 = max(x - 2, 0), max(y - 2, 0)
        x1, y1 = min(x + bw + 2, w), min(y + bh + 2, h)
        roi = cv2.subtract(gray[y0:y1, x0:x1], low)  # saturating uint8
        m = cv2.moments(roi, binaryImage=False)
        if m["m00"] <= 0:
            continue
        raw.append((m["m00"], m["m10"] + x0 * m["m00"], m["m01"] + y0 * m["m00"], area, x, x + bw))
    if wrap and len(raw) > 1:
        left = [b for b in raw if b[4] == 0]
        right = [b for b in raw if b[5] == w]
        if left and right:
            merged = list(right[0])
            for b in left:  # shift left-edge pieces by one strip width
                merged[0] += b[0]
                merged[1] += b[1] + w * b[0]
                merged[2] += b[2]
                merged[3] += b[3]
            raw = [b for b in raw if b not in left and b is not right[0]] + [tuple(merged)]  # type: ignore[list-item]
    blobs = []
    for m00, m10, m01, area, _, _ in raw:
        cx = (m10 / m00 + 0.5) % w if wrap else m10 / m00 + 0.5  # +0.5: pixel i's centre is at i + 0.5
        blobs.append(Blob(x=float(cx), y=float(m01 / m00 + 0.5), area=int(area)))
    return blobs


def detect_source(image: np.ndarray, camera: CameraModel, *, threshold: int = 128, min_area: int = 4,
                  sigma_px: float = 0.5, max_area_fraction: float = MAX_AREA_FRACTION) -> Detection:
    """Azimuth of the single bright blob in ``image`` through ``camera``.

    sigma_px: assumed centroid noise, px; the bearing sigma is sigma_px * |d az / dx|.
    max_area_fraction: a blob above this fraction of the image is no point source (a
    saturated frame, the sun, a lit wall; its centroid is the middle of the glare).
    No blob, several blobs, or a blob too large: azimuth None and the reason.
    """
    blobs = find_blobs(image, threshold=threshold, min_area=min_area, wrap=isinstance(camera, Equirectangular360))
    if not blobs:
        return Detection(None, None, NO_BLOB)
    if any(b.area > max_area_fraction * camera.width * camera.height for b in blobs):
        return Detection(None, None, BLOB_TOO_LARGE, tuple(blobs))
    if len(blobs) > 1:
        return Detection(None, None, SEVERAL_BLOBS, tuple(blobs))
    blob = blobs[0]
    sigma = sigma_px * camera.azimuth_per_pixel(blob.x)
    return Detection(camera.azimuth_of(blob.x), sigma, "", (blob,))
