"""The vision bridge: camera frames on Zenoh -> bearings on Zenoh.

Subscribes ``<prefix>/<vehicle>/camera`` (frames in the format of
:mod:`robustloc.bridges.frames`), finds the source with
:mod:`robustloc.bridges.detector` and publishes a
:class:`~robustloc.bridges.messages.Bearing` (azimuth rad, in the frame's "body" or
"world" frame, or rotated to "world" by the frame's heading) on
``<prefix>/<vehicle>/bearing``; counters and recent rejections on ``<prefix>/diagnostics``.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from robustloc.bridges import keys
from robustloc.bridges.detector import BLOB_TOO_LARGE, MAX_AREA_FRACTION, NO_BLOB, SEVERAL_BLOBS, detect_source
from robustloc.bridges.frames import FrameError, decode_frame
from robustloc.bridges.messages import Bearing, Diagnostics, Rejection
from robustloc.bridges.signing import PayloadKeys
from robustloc.bridges.zenoh_session import declare_bearing_publisher
from robustloc.errors import InputError

logger = logging.getLogger(__name__)

# rejection reasons of the bridge itself (diagnostic counter names; see also the detector's)
BAD_FRAME = "bad_frame"
WRONG_VEHICLE = "wrong_vehicle"


@dataclass(frozen=True)
class VisionSettings:
    """Detector settings: threshold (grey level), min_area (px), sigma_px (px),
    max_area_fraction (of the image: a larger blob is glare, no bearing);
    to_world: rotate body-frame azimuths by the frame's heading when it has one;
    diagnostics_interval: s between Diagnostics publications (0: only on close)."""

    threshold: int = 128
    min_area: int = 4
    sigma_px: float = 0.5
    max_area_fraction: float = MAX_AREA_FRACTION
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
        if not 0 < self.max_area_fraction <= 1:
            raise InputError(f"max_area_fraction must be in (0, 1], got {self.max_area_fraction!r}")
        if self.diagnostics_interval < 0 or self.queue_size < 1:
            raise InputError("diagnostics_interval must be >= 0 s and queue_size >= 1")


class VisionBridge:
    """Subscribe ``<prefix>/<vehicle>/camera``, publish :class:`Bearing` on ``<prefix>/<vehicle>/bearing``.

    Frames are decoded and analysed on a worker thread (the Zenoh thread only queues the
    bytes; when the queue is full the oldest frame is dropped and counted). Frames with no
    or several blobs or a blob too large for a point source, undecodable frames and frames of another vehicle publish nothing and
    are counted with their reason; :meth:`diagnostics` returns the counters and recent
    rejections, also published on ``<prefix>/diagnostics``.
    """

    def __init__(self, session: zenoh.Session, vehicle: int, prefix: str = keys.DEFAULT_PREFIX,
                 settings: VisionSettings | None = None, bearing_keys: PayloadKeys | None = None) -> None:
        self.vehicle = keys.check_vehicle(vehicle)
        #: HMAC of each bearing published (a service with ``bearing_key`` refuses unsigned ones)
        self.bearing_keys = bearing_keys
        if bearing_keys is not None:
            try:
                bearing_keys.sign(self.vehicle, b"")
            except KeyError:
                raise InputError(f"the bearing keys {bearing_keys!r} hold no key for vehicle {self.vehicle}") from None
        self.prefix = keys.check_prefix(prefix)
        self.settings = settings or VisionSettings()
        self.camera_key = keys.camera(prefix, vehicle)
        self.bearing_key = keys.bearing(prefix, vehicle)
        self.diagnostics_key = keys.diagnostics(prefix)
        self.component = f"vision-bridge/{vehicle}"
        self._counters: dict[str, int] = dict.fromkeys(
            ("frames", "bearings", NO_BLOB, SEVERAL_BLOBS, BLOB_TOO_LARGE, BAD_FRAME, WRONG_VEHICLE, "dropped"), 0)
        self._rejections: collections.deque[Rejection] = collections.deque(maxlen=self.settings.last_rejections)
        self._lock = threading.Lock()
        self._callbacks: list[Callable[[Bearing], None]] = []
        self._inbox: queue.Queue[bytes | None] = queue.Queue(maxsize=self.settings.queue_size)
        self._closed = threading.Event()
        # numbered and cached: a service that was down or cut off gets them back
        self._bearing_pub = declare_bearing_publisher(session, self.bearing_key, encoding=zenoh.Encoding.APPLICATION_JSON)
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
        det = detect_source(image, meta.camera, threshold=s.threshold, min_area=s.min_area, sigma_px=s.sigma_px,
                            max_area_fraction=s.max_area_fraction)
        if not det.ok:
            self._reject(det.reason, meta.time, f"{len(det.blobs)} blobs")
            return None
        azimuth, frame = det.azimuth, meta.frame
        if s.to_world and frame == "body" and meta.heading is not None:
            azimuth, frame = azimuth + meta.heading, "world"  # type: ignore[operator]
        bearing = Bearing(vehicle=self.vehicle, time=meta.time, azimuth=azimuth, frame=frame,  # type: ignore[arg-type]
                          sigma=det.sigma, sensor="camera", seq=meta.seq)  # type: ignore[arg-type]
        payload = bearing.to_bytes()
        if self.bearing_keys is None:
            self._bearing_pub.put(payload)
        else:
            self._bearing_pub.put(payload, attachment=self.bearing_keys.sign(self.vehicle, payload))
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
