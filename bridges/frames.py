"""Wire format of one camera sample (key ``<prefix>/<vehicle>/camera``).

``b"RLCF" | uint32 big-endian header length | UTF-8 JSON header | PNG or JPEG bytes``.
The header holds schema, time (s), vehicle, camera model (dict), frame ("body": azimuth
0 is the vehicle's heading; "world": azimuth 0 is north), heading (rad, world frame, of
the vehicle at capture; optional), seq and the image encoding.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from robustloc.bridges import keys
from robustloc.bridges.camera import CAMERA_MODELS, CameraModel, Equirectangular360, Pinhole
from robustloc.bridges.messages import BEARING_FRAMES
from robustloc.errors import InputError, WireError

FRAME_MAGIC = b"RLCF"
FRAME_SCHEMA = 1
ENCODINGS = ("png", "jpeg")


class FrameError(WireError):
    """A camera sample cannot be decoded."""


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


def split_frame(data: bytes | bytearray | memoryview) -> tuple[FrameMeta, str, memoryview]:
    """A camera sample's metadata, image encoding ("png" or "jpeg") and encoded image bytes,
    without decoding the image. Raises :class:`FrameError`."""
    view = memoryview(data)
    if len(view) < 8 or bytes(view[:4]) != FRAME_MAGIC:
        raise FrameError("camera sample does not start with the RLCF magic")
    (hlen,) = struct.unpack(">I", view[4:8])
    if hlen > len(view) - 8:
        raise FrameError(f"camera sample header length {hlen} exceeds the sample ({len(view)} bytes)")
    try:
        header = json.loads(bytes(view[8:8 + hlen]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise FrameError(f"camera frame header is not JSON: {exc}") from exc
    if not isinstance(header, dict) or header.get("type") != "camera_frame":
        raise FrameError("camera frame header has no type 'camera_frame'")
    if not isinstance(header.get("schema"), int) or header["schema"] > FRAME_SCHEMA:
        raise FrameError(f"camera frame schema {header.get('schema')!r} not supported")
    encoding = header.get("encoding", "jpeg")
    if encoding not in ENCODINGS:
        raise FrameError(f"camera frame encoding {encoding!r} is not one of {ENCODINGS}")
    return FrameMeta.from_dict(header), encoding, view[8 + hlen:]


def decode_frame(data: bytes | bytearray | memoryview, *, grayscale: bool = True) -> tuple[np.ndarray, FrameMeta]:
    """Inverse of :func:`encode_frame`: (image uint8, metadata). Raises :class:`FrameError`."""
    meta, _encoding, encoded = split_frame(data)
    image = cv2.imdecode(np.frombuffer(encoded, dtype=np.uint8),
                         cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_UNCHANGED)
    if image is None:
        raise FrameError("camera frame image could not be decoded (not PNG/JPEG?)")
    if image.shape[:2] != (meta.camera.height, meta.camera.width):
        raise FrameError(f"camera frame image is {image.shape[1]}x{image.shape[0]} px, header says "
                         f"{meta.camera.width}x{meta.camera.height}")
    return image, meta
