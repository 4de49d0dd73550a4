"""Vision bridge throughput and accuracy.

Renders N encoded 640x480 frames with known azimuths (rendering and encoding not
timed), then times decode + detection + azimuth on one core (cv2.setNumThreads(1)).
Rows: equirectangular 360 (JPEG q90, the default encoding; PNG), pinhole 90 deg (JPEG).
Targets: fps >= 200, max error <= 0.5 deg for equirectangular at 640 px.
The last line is one JSON object for the equirectangular JPEG row.

    python benchmarks/vision.py [--frames 500] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import cv2
import numpy as np

from robustloc.bridges.camera import Equirectangular360, Pinhole
from robustloc.bridges.detector import detect_source
from robustloc.bridges.frames import FrameMeta, decode_frame, encode_frame
from robustloc.bridges.messages import wrap_angle
from robustloc.sim.render import render_frame


def measure(camera, encoding: str, frames: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    half = math.pi if isinstance(camera, Equirectangular360) else math.radians(camera.hfov_deg) / 2 * 0.95
    truth = rng.uniform(-half, half, size=frames)
    payloads = [encode_frame(render_frame(float(az), camera, rng), FrameMeta(time=0.1 * i, vehicle=1, camera=camera),
                             encoding=encoding) for i, az in enumerate(truth)]
    errors = np.full(frames, np.inf)
    start = time.perf_counter()
    for i, data in enumerate(payloads):
        image, meta = decode_frame(data)
        det = detect_source(image, meta.camera)
        if det.ok:
            errors[i] = abs(wrap_angle(det.azimuth - truth[i]))
    elapsed = time.perf_counter() - start
    deg = np.degrees(errors)
    return {"camera": f"{camera.MODEL} {camera.width}x{camera.height}", "encoding": encoding,
            "fps": frames / elapsed, "max_error_deg": float(deg.max()), "median_error_deg": float(np.median(deg)),
            "missed": int(np.isinf(errors).sum()), "kbytes": sum(map(len, payloads)) / frames / 1024}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    rows = [
        measure(Equirectangular360(640, 480), "jpeg", args.frames, args.seed),
        measure(Equirectangular360(640, 480), "png", args.frames, args.seed),
        measure(Pinhole(640, 480, 90.0), "jpeg", args.frames, args.seed),
    ]
    print(f"{'camera':<28} {'enc':<5} {'fps':>8} {'max err deg':>12} {'median deg':>11} {'missed':>7} {'kB/frame':>9}")
    for r in rows:
        print(f"{r['camera']:<28} {r['encoding']:<5} {r['fps']:8.0f} {r['max_error_deg']:12.4f} "
              f"{r['median_error_deg']:11.4f} {r['missed']:7d} {r['kbytes']:9.1f}")
    main_row = rows[0]
    ok = main_row["fps"] >= 200 and main_row["max_error_deg"] <= 0.5
    print(f"targets (fps >= 200, max error <= 0.5 deg, equirectangular 640 px): {'met' if ok else 'NOT met'}")
    print(json.dumps({"fps": round(main_row["fps"], 1), "max_error_deg": round(main_row["max_error_deg"], 5),
                      "median_error_deg": round(main_row["median_error_deg"], 5), "frames": args.frames,
                      "encoding": main_row["encoding"], "camera": main_row["camera"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
