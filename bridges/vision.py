"""Camera frames -> bearings with OpenCV (issue 4 §5).

Pixel convention: continuous image coordinate x in [0, width), pixel i covers
[i, i+1) so its centre is i + 0.5. Azimuths are in the camera frame, rad, positive to
the right of the optical axis (from +x toward +y when the camera looks along +x, as
DESIGN §2), wrapped to (-pi, pi].

- :class:`Equirectangular360`: a 360 deg strip; x = width/2 is azimuth 0, x = 0 is -pi.
- :class:`Pinhole`: horizontal field of view ``hfov_deg``; ``x - cx = fx tan(azimuth)``.

Wire format of a camera sample (key ``<prefix>/<vehicle>/camera``):
``b"RLCF" | uint32 big-endian header length | UTF-8 JSON header | PNG or JPEG bytes``.
The header holds schema, time (s), vehicle, camera model (dict), frame ("body": azimuth
0 is the vehicle's heading; "world": azimuth 0 is north), heading (rad, world frame, of
the vehicle at capture; optional), seq and the image encoding.

:func:`render_frame` draws synthetic frames (source as a bright anti-aliased disc on a
noisy background, optional distractor); ``sim/`` reuses it.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import queue
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import zenoh

from robustloc.bridges import keys
from robustloc.bridges.messages import BEARING_FRAMES, Bearing, Diagnostics, Rejection, wrap_angle
from robustloc.errors import InputError, WireError

logger = logging.getLogger(__name__)

FRAME_MAGIC = b"RLCF"
FRAME_SCHEMA = 1
ENCODINGS = ("png", "jpeg")

# rejection reasons (diagnostic counter names)
NO_BLOB = "no_blob"
SEVERAL_BLOBS = "several_blobs"
BAD_FRAME = "bad_frame"
WRONG_VEHICLE = "wrong_vehicle"


class FrameError(WireError):
    """A camera sample cannot be decoded."""


# ---------------------------------------------------------------- camera models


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


def camera_from_dict(obj: Mapping[str, Any]) -> CameraModel:
    """Camera model from its ``to_dict()`` form; unknown keys ignored."""
    if not isinstance(obj, Mapping):
        raise FrameError(f"camera must be an object, got {type(obj).__name__}")
    model = obj.get("model")
    if model not in CAMERA_MODELS:
        raise FrameError(f"unknown camera model {model!r}; expected one of {sorted(CAMERA_MODELS)}")
    try:
        if model == Pinhole.MODEL:
            return Pinhole(int(obj["width"]), int(obj["height"]), float(obj["hfov_deg"]))
        return Equirectangular360(int(obj["width"]), int(obj["height"]))
    except (KeyError, TypeError, ValueError, InputError) as exc:
        raise FrameError(f"invalid {model} camera {dict(obj)}: {exc}") from exc


# ---------------------------------------------------------------- renderer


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


# ---------------------------------------------------------------- encoding


@dataclass(frozen=True)
class FrameMeta:
    """Metadata of one camera frame.

    time: s (capture). vehicle: MAVLink system id. camera: model. frame: "body" or "world"
    (what azimuth 0 of the camera points at). heading: rad, world frame, vehicle heading
    at capture (optional). seq: frame counter.
    """

    time: float
    vehicle: int
    camera: CameraModel
    frame: str = "body"
    heading: float | None = None
    seq: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.time, (int, float)) or not math.isfinite(self.time):
            raise InputError(f"frame time must be finite seconds, got {self.time!r}")
        keys.check_vehicle(self.vehicle)
        if self.frame not in BEARING_FRAMES:
            raise InputError(f"frame must be one of {BEARING_FRAMES}, got {self.frame!r}")
        if self.heading is not None and not (isinstance(self.heading, (int, float)) and math.isfinite(self.heading)):
            raise InputError(f"heading must be finite radians or None, got {self.heading!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"schema": FRAME_SCHEMA, "type": "camera_frame", "time": float(self.time), "vehicle": self.vehicle,
                "camera": self.camera.to_dict(), "frame": self.frame,
                "heading": None if self.heading is None else float(self.heading), "seq": int(self.seq)}

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any]) -> "FrameMeta":
        try:
            return cls(time=float(obj["time"]), vehicle=int(obj["vehicle"]), camera=camera_from_dict(obj["camera"]),
                       frame=obj.get("frame", "body"), heading=obj.get("heading"), seq=int(obj.get("seq", 0)))
        except KeyError as exc:
            raise FrameError(f"camera frame header is missing field {exc.args[0]!r}") from exc
        except (TypeError, ValueError, InputError) as exc:
            raise FrameError(f"camera frame header is invalid: {exc}") from exc


def encode_frame(image: np.ndarray, meta: FrameMeta, *, encoding: str = "jpeg", jpeg_quality: int = 90,
                 png_compression: int = 1) -> bytes:
    """Encode ``image`` (uint8 gray or BGR, size matching ``meta.camera``) with its metadata."""
    if encoding not in ENCODINGS:
        raise InputError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise InputError("image must be a uint8 numpy array (H, W) or (H, W, 3)")
    if image.shape[:2] != (meta.camera.height, meta.camera.width):
        raise InputError(f"image is {image.shape[1]}x{image.shape[0]} px but the camera is "
                         f"{meta.camera.width}x{meta.camera.height}")
    if encoding == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)])
    else:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise InputError(f"OpenCV could not encode the image as {encoding}")
    header = json.dumps({**meta.to_dict(), "encoding": encoding}, allow_nan=False).encode("utf-8")
    return FRAME_MAGIC + struct.pack(">I", len(header)) + header + buf.tobytes()


def decode_frame(data: bytes | bytearray | memoryview, *, grayscale: bool = True) -> tuple[np.ndarray, FrameMeta]:
    """Inverse of :func:`encode_frame`: (image uint8, metadata). Raises :class:`FrameError`."""
    view = memoryview(data)
    if len(view) < 8 or bytes(view[:4]) != FRAME_MAGIC:
        raise FrameError("camera sample does not start with the RLCF magic")
    (hlen,) = struct.unpack(">I", view[4:8])
    if hlen > len(view) - 8:
        raise FrameError(f"camera sample header length {hlen} exceeds the sample ({len(view)} bytes)")
    try:
        header = json.loads(bytes(view[8:8 + hlen]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FrameError(f"camera frame header is not JSON: {exc}") from exc
    if not isinstance(header, dict) or header.get("type") != "camera_frame":
        raise FrameError("camera frame header has no type 'camera_frame'")
    if not isinstance(header.get("schema"), int) or header["schema"] > FRAME_SCHEMA:
        raise FrameError(f"camera frame schema {header.get('schema')!r} not supported")
    meta = FrameMeta.from_dict(header)
    image = cv2.imdecode(np.frombuffer(view[8 + hlen:], dtype=np.uint8),
                         cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FrameError("camera frame image could not be decoded (not PNG/JPEG?)")
    if image.shape[:2] != (meta.camera.height, meta.camera.width):
        raise FrameError(f"camera frame image is {image.shape[1]}x{image.shape[0]} px, header says "
                         f"{meta.camera.width}x{meta.camera.height}")
    return image, meta


# ---------------------------------------------------------------- detection


@dataclass(frozen=True)
class Blob:
    """A bright region: intensity-weighted centroid (x, y) in continuous px, area in px."""

    x: float
    y: float
    area: int


@dataclass(frozen=True)
class Detection:
    """Result of :func:`detect_source`: azimuth (rad, camera frame) and its sigma (rad),
    or azimuth None with ``reason`` ("no_blob" / "several_blobs")."""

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
                  sigma_px: float = 0.5) -> Detection:
    """Azimuth of the single bright blob in ``image`` through ``camera``.

    sigma_px: assumed centroid noise, px; the bearing sigma is sigma_px * |d az / dx|.
    No blob or several blobs: azimuth None and the reason.
    """
    blobs = find_blobs(image, threshold=threshold, min_area=min_area, wrap=isinstance(camera, Equirectangular360))
    if not blobs:
        return Detection(None, None, NO_BLOB)
    if len(blobs) > 1:
        return Detection(None, None, SEVERAL_BLOBS, tuple(blobs))
    blob = blobs[0]
    sigma = sigma_px * camera.azimuth_per_pixel(blob.x)
    return Detection(camera.azimuth_of(blob.x), sigma, "", (blob,))


# ---------------------------------------------------------------- bridge


@dataclass(frozen=True)
class VisionSettings:
    """Detector settings: threshold (grey level), min_area (px), sigma_px (px);
    to_world: rotate body-frame azimuths by the frame's heading when it has one;
    diagnostics_interval: s between Diagnostics publications (0: only on close)."""

    threshold: int = 128
    min_area: int = 4
    sigma_px: float = 0.5
    to_world: bool = False
    diagnostics_interval: float = 5.0
    queue_size: int = 4
    last_rejections: int = 10

    def __post_init__(self) -> None:
        if not 0 < self.threshold < 255:
            raise InputError(f"threshold must be in 1..254, got {self.threshold!r}")
        if self.min_area < 1:
            raise InputError(f"min_area must be >= 1 px, got {self.min_area!r}")
        if not (self.sigma_px > 0 and math.isfinite(self.sigma_px)):
            raise InputError(f"sigma_px must be > 0 px, got {self.sigma_px!r}")
        if self.diagnostics_interval < 0 or self.queue_size < 1:
            raise InputError("diagnostics_interval must be >= 0 s and queue_size >= 1")


class VisionBridge:
    """Subscribe ``<prefix>/<vehicle>/camera``, publish :class:`Bearing` on ``<prefix>/<vehicle>/bearing``.

    Frames are decoded and analysed on a worker thread (the Zenoh thread only queues the
    bytes; when the queue is full the oldest frame is dropped and counted). Frames with no
    or several blobs, undecodable frames and frames of another vehicle publish nothing and
    are counted with their reason; :meth:`diagnostics` returns the counters and recent
    rejections, also published on ``<prefix>/diagnostics``.
    """

    def __init__(self, session: zenoh.Session, vehicle: int, prefix: str = keys.DEFAULT_PREFIX,
                 settings: VisionSettings | None = None) -> None:
        self.vehicle = keys.check_vehicle(vehicle)
        self.prefix = keys.check_prefix(prefix)
        self.settings = settings or VisionSettings()
        self.camera_key = keys.camera(prefix, vehicle)
        self.bearing_key = keys.bearing(prefix, vehicle)
        self.diagnostics_key = keys.diagnostics(prefix)
        self.component = f"vision-bridge/{vehicle}"
        self._counters: dict[str, int] = dict.fromkeys(
            ("frames", "bearings", NO_BLOB, SEVERAL_BLOBS, BAD_FRAME, WRONG_VEHICLE, "dropped"), 0)
        self._rejections: collections.deque[Rejection] = collections.deque(maxlen=self.settings.last_rejections)
        self._lock = threading.Lock()
        self._callbacks: list[Callable[[Bearing], None]] = []
        self._inbox: queue.Queue[bytes | None] = queue.Queue(maxsize=self.settings.queue_size)
        self._closed = threading.Event()
        self._bearing_pub = session.declare_publisher(self.bearing_key, encoding=zenoh.Encoding.APPLICATION_JSON)
        self._diag_pub = session.declare_publisher(self.diagnostics_key, encoding=zenoh.Encoding.APPLICATION_JSON)
        self._subscriber = session.declare_subscriber(self.camera_key, self._on_sample)
        self._worker = threading.Thread(target=self._run, name=f"vision-bridge-{vehicle}", daemon=True)
        self._worker.start()
        logger.info("vision bridge vehicle %d: %s -> %s", vehicle, self.camera_key, self.bearing_key)

    def add_callback(self, fn: Callable[[Bearing], None]) -> None:
        """Call ``fn(bearing)`` for each published bearing (worker thread; keep it quick)."""
        self._callbacks.append(fn)

    @property
    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counters)

    def diagnostics(self) -> Diagnostics:
        with self._lock:
            return Diagnostics(counters=dict(self._counters), last_rejections=tuple(self._rejections),
                               component=self.component, time=time.time())

    def process(self, data: bytes) -> Bearing | None:
        """Handle one camera sample synchronously; returns the bearing published, if any."""
        self._count("frames")
        try:
            image, meta = decode_frame(data)
        except FrameError as exc:
            self._reject(BAD_FRAME, time.time(), str(exc))
            return None
        if meta.vehicle != self.vehicle:
            self._reject(WRONG_VEHICLE, meta.time, f"frame from vehicle {meta.vehicle}")
            return None
        s = self.settings
        det = detect_source(image, meta.camera, threshold=s.threshold, min_area=s.min_area, sigma_px=s.sigma_px)
        if not det.ok:
            self._reject(det.reason, meta.time, f"{len(det.blobs)} blobs")
            return None
        azimuth, frame = det.azimuth, meta.frame
        if s.to_world and frame == "body" and meta.heading is not None:
            azimuth, frame = azimuth + meta.heading, "world"  # type: ignore[operator]
        bearing = Bearing(vehicle=self.vehicle, time=meta.time, azimuth=azimuth, frame=frame,  # type: ignore[arg-type]
                          sigma=det.sigma, sensor="camera", seq=meta.seq)  # type: ignore[arg-type]
        self._bearing_pub.put(bearing.to_bytes())
        self._count("bearings")
        for fn in list(self._callbacks):
            try:
                fn(bearing)
            except Exception:  # a user callback must not kill the bridge
                logger.exception("vision bearing callback %r failed", fn)
        return bearing

    def publish_diagnostics(self) -> None:
        self._diag_pub.put(self.diagnostics().to_bytes())

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        try:
            self._subscriber.undeclare()
        except (zenoh.ZError, RuntimeError) as exc:
            logger.debug("undeclare failed: %s", exc)
        try:
            self._inbox.put_nowait(None)
        except queue.Full:
            try:
                self._inbox.get_nowait()
            except queue.Empty:
                pass
            self._inbox.put_nowait(None)
        self._worker.join(timeout=5.0)
        try:
            self.publish_diagnostics()
        except zenoh.ZError as exc:
            logger.debug("final diagnostics not published: %s", exc)
        for pub in (self._bearing_pub, self._diag_pub):
            try:
                pub.undeclare()
            except (zenoh.ZError, RuntimeError) as exc:
                logger.debug("undeclare failed: %s", exc)
        logger.info("vision bridge vehicle %d closed: %s", self.vehicle, self.counters)

    def __enter__(self) -> "VisionBridge":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ internals

    def _count(self, name: str) -> None:
        with self._lock:
            self._counters[name] = self._counters.get(name, 0) + 1

    def _reject(self, reason: str, t: float, detail: str) -> None:
        with self._lock:
            self._counters[reason] = self._counters.get(reason, 0) + 1
            self._rejections.append(Rejection(key=self.camera_key, reason=reason, time=float(t)))
        logger.debug("vision bridge vehicle %d: no bearing (%s: %s)", self.vehicle, reason, detail)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        while True:
            try:
                self._inbox.put_nowait(data)
                return
            except queue.Full:  # keep the newest frames
                try:
                    self._inbox.get_nowait()
                    self._count("dropped")
                except queue.Empty:
                    pass

    def _run(self) -> None:
        last_diag = time.monotonic()
        interval = self.settings.diagnostics_interval
        while True:
            try:
                data = self._inbox.get(timeout=min(interval, 1.0) if interval > 0 else 1.0)
            except queue.Empty:
                data = b""
            if data is None:
                return
            if data:
                try:
                    self.process(data)
                except zenoh.ZError as exc:
                    logger.warning("vision bridge cannot publish: %s", exc)
            if interval > 0 and time.monotonic() - last_diag >= interval:
                last_diag = time.monotonic()
                try:
                    self.publish_diagnostics()
                except zenoh.ZError as exc:
                    logger.warning("vision bridge cannot publish diagnostics: %s", exc)
