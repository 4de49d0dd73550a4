"""robustloc.bridges: wire formats only (DESIGN §1, §5).

- :mod:`~robustloc.bridges.zenoh_session`: ZenohSettings, make_config, open_session, CLI helpers.
- :mod:`~robustloc.bridges.keys`: every Zenoh key expression.
- :mod:`~robustloc.bridges.messages`: Bearing, Estimate, Plan, Diagnostics (JSON).
- :mod:`~robustloc.bridges.mavlink_link`: MavlinkLink, MAVLink 2 over Zenoh, one raw frame per sample.
- :mod:`~robustloc.bridges.signing`: MAVLink 2 signing (key file 0600, persisted timestamp).
- :mod:`~robustloc.bridges.router`: UdpRouter, Zenoh <-> UDP/TCP (MAVProxy, QGroundControl, ArduPilot SITL).
- :mod:`~robustloc.bridges.camera`: camera models (pixel column <-> azimuth).
- :mod:`~robustloc.bridges.frames`: camera frame wire format (FrameMeta, encode_frame, decode_frame).
- :mod:`~robustloc.bridges.detector`: OpenCV source detector (detect_source).
- :mod:`~robustloc.bridges.vision`: VisionBridge, camera frames -> bearings over Zenoh.

Depends on pymavlink, zenoh, cv2 and numpy only; never on graphs, sim or service.
Submodules are imported on demand so ``import robustloc.bridges.messages`` does not load OpenCV.
"""
