"""Vision bridge: renderer, camera models, encoding, detector accuracy, VisionBridge over Zenoh."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
import zenoh
import zenoh.ext
from conftest import wait_until

from robustloc.bridges import keys
from robustloc.bridges.messages import Bearing, Diagnostics, wrap_angle
from robustloc.bridges.camera import Equirectangular360, Pinhole
from robustloc.bridges.detector import BLOB_TOO_LARGE, NO_BLOB, SEVERAL_BLOBS, detect_source
from robustloc.bridges.frames import FrameError, FrameMeta, camera_from_dict, decode_frame, encode_frame
from robustloc.bridges.vision import VisionBridge, VisionSettings
from robustloc.errors import InputError
from robustloc.sim.render import render_frame

EQUI = Equirectangular360(640, 480)
PINHOLE = Pinhole(640, 480, 90.0)


def _err_deg(a, b):
    return abs(math.degrees(wrap_angle(a - b)))


def test_camera_models_invert_and_round_trip():
    for cam in (EQUI, PINHOLE, Pinhole(320, 240, 60.0)):
        assert camera_from_dict(cam.to_dict()) == cam
        for az in (-0.5, -0.1, 0.0, 0.3, 0.5):
            col = cam.column_of(az)
            assert col is not None and cam.azimuth_of(col) == pytest.approx(az, abs=1e-12)
    assert EQUI.azimuth_of(320.0) == 0.0 and EQUI.azimuth_of(0.0) == math.pi
    assert PINHOLE.column_of(math.radians(50)) is None  # outside the 90 deg field of view
    assert PINHOLE.fx == pytest.approx(320.0)
    with pytest.raises(InputError):
        Pinhole(640, 480, 200.0)
    with pytest.raises(FrameError):
        camera_from_dict({"model": "fisheye", "width": 640, "height": 480})


@pytest.mark.parametrize("camera, span_deg", [(EQUI, 180.0), (PINHOLE, 43.0)], ids=["equirectangular", "pinhole"])
def test_detection_accuracy(camera, span_deg):
    rng = np.random.default_rng(1)
    truth = list(rng.uniform(-math.radians(span_deg), math.radians(span_deg), size=40))
    if isinstance(camera, Equirectangular360):
        truth += [math.pi, -math.pi + 0.004, math.pi - 0.01]  # blobs split by the 360 deg seam
    errors = []
    for az in truth:
        image, meta = decode_frame(encode_frame(render_frame(az, camera, rng), FrameMeta(0.0, 1, camera)))
        det = detect_source(image, meta.camera)
        assert det.ok, (az, det.reason)
        errors.append(_err_deg(det.azimuth, az))
        assert 0 < det.sigma < math.radians(1.0)
    assert max(errors) <= 0.5  # issue target at 640 px
    assert np.median(errors) < 0.1


def test_color_and_png_frames():
    rng = np.random.default_rng(2)
    image = render_frame(0.4, EQUI, rng, color=True)
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8
    decoded, meta = decode_frame(encode_frame(image, FrameMeta(1.0, 2, EQUI, frame="world", heading=0.5, seq=3),
                                              encoding="png"))
    assert decoded.shape == (480, 640)
    assert meta == FrameMeta(1.0, 2, EQUI, frame="world", heading=0.5, seq=3)
    assert np.array_equal(decoded, image[:, :, 0])  # PNG is lossless
    assert _err_deg(detect_source(decoded, EQUI).azimuth, 0.4) < 0.1


def test_no_blob_and_two_blobs_rejected_with_reason():
    rng = np.random.default_rng(3)
    none = detect_source(render_frame(None, EQUI, rng), EQUI)
    assert not none.ok and none.reason == NO_BLOB
    two = detect_source(render_frame(0.2, EQUI, rng, distractor=True), EQUI)
    assert not two.ok and two.reason == SEVERAL_BLOBS and len(two.blobs) == 2
    outside = detect_source(render_frame(math.radians(60), PINHOLE, rng), PINHOLE)
    assert outside.reason == NO_BLOB
    two_pinhole = detect_source(render_frame(0.1, PINHOLE, rng, distractor=-0.5), PINHOLE)
    assert two_pinhole.reason == SEVERAL_BLOBS


@pytest.mark.parametrize("camera", [EQUI, Pinhole(640, 480, 60.0)], ids=["equirectangular", "pinhole-60"])
def test_a_saturated_or_glared_frame_gives_no_bearing(camera):
    """A frame blown out to white, or half of it lit (the sun, a wall): one huge "blob" whose
    centroid is the middle of the glare. It was published as a bearing at the camera axis
    (or the glare's middle) with the half-pixel sigma of a point source; now refused."""
    rng = np.random.default_rng(5)
    white = np.full((camera.height, camera.width), 255, np.uint8)
    half = render_frame(None, camera, rng)
    half[:, camera.width // 2:] = 250
    for image in (white, half):
        det = detect_source(image, camera)
        assert not det.ok and det.reason == BLOB_TOO_LARGE and det.azimuth is None
    # glare beside the source: no bearing either (the exposure is not to be trusted)
    glare = render_frame(0.2, camera, rng)
    glare[:camera.height // 3, :] = 255
    assert detect_source(glare, camera).reason == BLOB_TOO_LARGE
    # a close source, a disc of radius 25 px (0.6 % of the image), is still one
    near = render_frame(0.2, camera, rng, radius=25.0)
    assert _err_deg(detect_source(near, camera).azimuth, 0.2) < 0.1
    assert detect_source(near, camera, max_area_fraction=0.001).reason == BLOB_TOO_LARGE
    with pytest.raises(InputError, match="max_area_fraction"):
        VisionSettings(max_area_fraction=0.0)


@pytest.mark.parametrize("data, why", [
    (b"", "magic"),
    (b"RLCF\x00\x00\xff\xff{}", "header length"),
    (b"RLCF\x00\x00\x00\x02{}", "camera_frame"),
    (b"RLCF\x00\x00\x00\x04nope", "JSON"),
])
def test_bad_frames_rejected(data, why):
    with pytest.raises(FrameError, match=why):
        decode_frame(data)


def test_frame_size_must_match_camera():
    with pytest.raises(InputError, match="640x480"):
        encode_frame(np.zeros((100, 100), np.uint8), FrameMeta(0.0, 1, EQUI))
    good = encode_frame(np.zeros((480, 640), np.uint8), FrameMeta(0.0, 1, EQUI))
    lying = good.replace(b'"width": 640', b'"width": 320')
    with pytest.raises(FrameError, match="header says"):
        decode_frame(lying)


def test_vision_bridge_over_zenoh(zenoh_pair):
    """Frames published on session b reach the bridge on session a; bearings come back to b."""
    rng = np.random.default_rng(4)
    bearings: list[Bearing] = []
    diags: list[Diagnostics] = []
    got = threading.Event()

    def on_bearing(sample):
        bearings.append(Bearing.from_bytes(sample.payload.to_bytes()))
        got.set()

    sub = zenoh_pair.b.declare_subscriber(keys.bearing("robustloc", 1), on_bearing)
    dsub = zenoh_pair.b.declare_subscriber(keys.diagnostics("robustloc"),
                                           lambda s: diags.append(Diagnostics.from_bytes(s.payload.to_bytes())))
    settings = VisionSettings(diagnostics_interval=0.0, to_world=True, queue_size=8)   # the burst of 6 fits
    with VisionBridge(zenoh_pair.a, 1, settings=settings) as bridge:
        # BLOCK: six ~100 kB frames in a burst must not be dropped by Zenoh's congestion control
        pub = zenoh_pair.b.declare_publisher(keys.camera("robustloc", 1),
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status.matching, 5.0)
        # rejected frames first: no blob, two blobs, not a frame, other vehicle
        pub.put(encode_frame(render_frame(None, EQUI, rng), FrameMeta(1.0, 1, EQUI)))
        pub.put(encode_frame(render_frame(0.1, EQUI, rng, distractor=True), FrameMeta(2.0, 1, EQUI)))
        pub.put(b"junk")
        pub.put(encode_frame(render_frame(0.1, EQUI, rng), FrameMeta(3.0, 2, EQUI)))
        pub.put(encode_frame(np.full((480, 640), 255, np.uint8), FrameMeta(3.5, 1, EQUI)))   # saturated
        frame = render_frame(0.3, EQUI, rng)
        pub.put(encode_frame(frame, FrameMeta(time=4.0, vehicle=1, camera=EQUI, frame="body", heading=1.0, seq=9)))
        assert got.wait(10.0)
        # the bearing is counted just after it is published
        counters = wait_until(lambda: (c := bridge.counters)["bearings"] == 1 and c, 5.0)
        pub.undeclare()
    b = bearings[0]
    assert len(bearings) == 1
    assert b.vehicle == 1 and b.time == 4.0 and b.seq == 9 and b.sensor == "camera"
    assert b.frame == "world" and _err_deg(b.azimuth, 1.3) < 0.1  # body 0.3 rad + heading 1.0 rad
    assert b.sigma == pytest.approx(0.5 * 2 * math.pi / 640)
    assert counters["frames"] == 6 and counters["bearings"] == 1 and counters["blob_too_large"] == 1
    assert counters["no_blob"] == 1 and counters["several_blobs"] == 1
    assert counters["bad_frame"] == 1 and counters["wrong_vehicle"] == 1
    # on close the bridge publishes its diagnostics
    assert wait_until(lambda: diags, 5.0)
    reasons = [r.reason for r in diags[-1].last_rejections]
    assert reasons == ["no_blob", "several_blobs", "bad_frame", "wrong_vehicle", "blob_too_large"]
    assert diags[-1].component == "vision-bridge/1"
    sub.undeclare()
    dsub.undeclare()


def test_a_subscriber_that_was_not_there_gets_the_bridges_bearings_from_its_cache(zenoh_pair):
    """The bridge's bearings are numbered and cached, as the SITL's goniometer's: a service
    that was down when they were published (or whose link Zenoh closed) declares its
    advanced subscriber with history and recovery and gets them back, in order."""
    rng = np.random.default_rng(5)
    settings = VisionSettings(diagnostics_interval=0.0, to_world=True, queue_size=8)
    with VisionBridge(zenoh_pair.a, 1, settings=settings) as bridge:
        pub = zenoh_pair.b.declare_publisher(keys.camera("robustloc", 1),
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: pub.matching_status.matching, 5.0)
        for i in range(3):   # published while nobody subscribes to the bearings
            pub.put(encode_frame(render_frame(0.1 * i, EQUI, rng),
                                 FrameMeta(time=1.0 + i, vehicle=1, camera=EQUI, frame="world", seq=i)))
        assert wait_until(lambda: bridge.counters["bearings"] == 3, 10.0), bridge.counters
        got: list[Bearing] = []
        sub = zenoh.ext.declare_advanced_subscriber(   # as the service declares it (service/daemon.py)
            zenoh_pair.b, keys.bearing("robustloc", 1), lambda s: got.append(Bearing.from_bytes(s.payload.to_bytes())),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
            recovery=zenoh.ext.RecoveryConfig(heartbeat=True), subscriber_detection=True)
        try:
            assert wait_until(lambda: len(got) == 3, 10.0), got
            assert [b.seq for b in got] == [0, 1, 2] and [b.time for b in got] == [1.0, 2.0, 3.0]
        finally:
            sub.undeclare()
            pub.undeclare()
